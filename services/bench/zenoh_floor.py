"""Zenoh's own latency floor, measured like the fleet is: peers on loopback, the fleet's config.

Two chains run side by side (their rounds interleaved, so both see the same background load):

* ``pingpong``: this process puts a Frame-sized payload, one echo process puts it back: 2 hops;
* ``chain3``: this process -> echo A -> echo B -> this process, like Frame (mocap_sim) ->
  References (coordinator) -> VelocityCommand (agent) -> mocap_sim: 3 hops, with each hop's
  message size and publisher options (frame: congestion BLOCK, references: express, command:
  default).

Every process opens its session from :class:`~services.common.bus.BusConfig` (peer mode,
``deploy/zenoh/peer.json5``, gossip, explicit 127.0.0.1 endpoints): the echoes connect to this
process (the hub, as the launcher is) and listen on a port of their own. Echoes put from the
receiving callback (``in_link_order``, no thread hand-off: the floor). This process takes the
arrival time at the entry of a plain-function callback, as mocap_sim does for commands. Pings go
out at the fleet's rate (120 Hz), one at a time.

``python -m services.bench.zenoh_floor echo --in-key K --out-key K ...`` is the echo process.
"""

from __future__ import annotations

import argparse
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import zenoh

from conga import keys
from conga.messages import BodyPose, Frame, References, RobotRef, Role, Status, VelocityCommand
from services import priority as priority_lib
from services.bench import procstat
from services.bench.table import BenchError
from services.common.receive import in_link_order
from services.common.zenoh_config import BusConfig, endpoint, free_ports, open_session

FLEET = "benchfloor"
_SEQ = struct.Struct("<Q")
PUBLISHERS = ("block", "express", "default")


def message_sizes(robots: int = 4) -> dict[str, int]:
    """Encoded sizes of the three messages of the fleet's chain (typical field values): a frame
    of ``robots`` bodies, the references of that many robots, one command."""
    stamp, wall, epoch = 12_345_678_901, 1_765_632_000_000_000_000, 1_765_632_000_000_000_000
    ids = [f"tb{i}" for i in range(robots)]
    bodies = tuple(BodyPose(rid, 1.2345, -2.345, 0.123, True) for rid in ids)
    frame = Frame(seq=123456, stamp_ns=stamp, source="mocap_sim", epoch=epoch, frame=1481,
                  sent_ns=stamp, wall_ns=wall, bodies=bodies)  # fmt: skip
    refs = tuple(
        RobotRef(rid, i, Role.FOLLOWER, 12.345, 1.2345, -2.345, 0.123, 0.18, 0.01, 0.05, b)
        for i, (rid, b) in enumerate(zip(ids, bodies, strict=True))
    )
    references = References(seq=123456, stamp_ns=stamp, epoch=epoch, frame_source="mocap_sim",
                            frame_epoch=epoch, frame=1481, frame_sent_ns=stamp, frame_wall_ns=wall,
                            path_id=3, v_cmd_mps=0.18, v_line_mps=0.18, estop=False, refs=refs)  # fmt: skip
    cmd = VelocityCommand(seq=123456, stamp_ns=stamp, robot_id="tb12", epoch=epoch,
                          frame_source="mocap_sim", frame_epoch=epoch, frame=1481, u_mps=0.18,
                          omega_radps=0.01, frame_wall_ns=wall, status=Status.TRACKING)  # fmt: skip
    return {
        "pose": len(frame.encode()),
        "reference": len(references.encode()),
        "command": len(cmd.encode()),
    }


def _publisher(session: zenoh.Session, key: str, kind: str) -> zenoh.Publisher:
    if kind == "block":
        return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    if kind == "express":
        return session.declare_publisher(key, express=True)
    return session.declare_publisher(key)


def _payload(seq: int, size: int) -> bytes:
    return _SEQ.pack(seq) + bytes(max(0, size - _SEQ.size))


# --- the echo process -------------------------------------------------------------------------


def echo_main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.bench.zenoh_floor echo")
    p.add_argument("role", choices=["echo"])
    p.add_argument("--listen", required=True)
    p.add_argument("--connect", required=True)
    p.add_argument("--in-key", required=True)
    p.add_argument("--out-key", required=True)
    p.add_argument("--out-bytes", type=int, required=True)
    p.add_argument("--publisher", choices=PUBLISHERS, default="default")
    ns = p.parse_args(argv)
    stop = threading.Event()
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: stop.set())
    cfg = BusConfig(listen=(ns.listen,), connect=(ns.connect,))
    pad = bytes(max(0, ns.out_bytes - _SEQ.size))
    with open_session(cfg) as session:
        pub = _publisher(session, ns.out_key, ns.publisher)

        def echo(sample: zenoh.Sample) -> None:
            pub.put(sample.payload.to_bytes()[: _SEQ.size] + pad)

        session.declare_subscriber(ns.in_key, in_link_order(echo))
        stop.wait()
    return 0


# --- the measuring side -----------------------------------------------------------------------


@dataclass
class _Chain:
    name: str
    back_key: str
    size: int
    publisher: zenoh.Publisher
    rtt_ms: list[float] = field(default_factory=list)
    _sent_ns: int = 0
    _seq: int = -1
    _got: threading.Event = field(default_factory=threading.Event)

    def on_back(self, sample: zenoh.Sample) -> None:
        arrival_ns = time.time_ns()
        (seq,) = _SEQ.unpack_from(sample.payload.to_bytes())
        if seq == self._seq:
            self.rtt_ms.append((arrival_ns - self._sent_ns) / 1e6)
            self._got.set()

    def ping(self, seq: int, timeout_s: float) -> bool:
        self._got.clear()
        self._seq = seq
        self._sent_ns = time.time_ns()
        self.publisher.put(_payload(seq, self.size))
        return self._got.wait(timeout_s)


@dataclass(frozen=True, kw_only=True)
class FloorResult:
    pingpong_ms: np.ndarray
    chain3_ms: np.ndarray
    sizes: dict[str, int]
    echo_cpu_us: float
    """CPU time of an echo process per message it received and sent (median of the three)."""


def _spawn_echo(
    hub: int, port: int, in_key: str, out_key: str, size: int, publisher: str
) -> subprocess.Popen[bytes]:
    argv = [sys.executable, "-m", "services.bench.zenoh_floor", "echo"]
    argv += ["--listen", endpoint(port), "--connect", endpoint(hub)]
    argv += ["--in-key", in_key, "--out-key", out_key, "--out-bytes", str(size)]
    argv += ["--publisher", publisher]
    return subprocess.Popen(argv, stdin=subprocess.DEVNULL, env=dict(os.environ))


def _stop(procs: list[subprocess.Popen[bytes]]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(10.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def measure(
    *, samples: int, rate_hz: float = 120.0, rounds: int = 4, priority: str = "normal"
) -> FloorResult:
    """``samples`` round trips of each chain (after a warm-up), in ``rounds`` interleaved rounds.

    ``priority`` (:func:`services.priority.resolve`'s policy): the chain's processes are raised
    as the fleet's would be (this process as the first stage, the echoes as the coordinator and
    the agent), so fleet and floor are compared on equal terms; this process is ordinary again
    afterwards."""
    sizes = message_sizes()
    hub, p_pong, p_a, p_b = free_ports(4)
    pp_out, pp_back = keys.odom(FLEET, "pp"), keys.command(FLEET, "pp")
    c_out, c_mid, c_back = (
        keys.frames(FLEET),
        keys.references(FLEET),
        keys.command(FLEET, "c3"),
    )
    procs = [
        _spawn_echo(hub, p_pong, pp_out, pp_back, sizes["command"], "default"),
        _spawn_echo(hub, p_a, c_out, c_mid, sizes["reference"], "express"),
        _spawn_echo(hub, p_b, c_mid, c_back, sizes["command"], "default"),
    ]
    for proc, role in zip(procs, ("robot_agent", "coordinator", "robot_agent"), strict=True):
        priority_lib.apply(proc.pid, role, priority)
    priority_lib.apply(os.getpid(), "mocap_sim", priority)
    try:
        with open_session(BusConfig(listen=(endpoint(hub),))) as session:
            chains = [
                _Chain("pingpong", pp_back, sizes["pose"], _publisher(session, pp_out, "block")),
                _Chain("chain3", c_back, sizes["pose"], _publisher(session, c_out, "block")),
            ]  # fmt: skip
            for c in chains:
                session.declare_subscriber(c.back_key, c.on_back)
            _warm_up(chains, procs)
            cpu0 = [procstat.read(p.pid) for p in procs]
            period_s = 1.0 / rate_hz
            seq = 1_000
            per_round = -(-samples // rounds)
            for _ in range(rounds):
                for c in chains:
                    next_s = time.monotonic()
                    for _ in range(per_round):
                        seq += 1
                        c.ping(seq, 1.0)
                        next_s += period_s
                        time.sleep(max(0.0, next_s - time.monotonic()))
            cpu1 = [procstat.read(p.pid) for p in procs]
            handled = [per_round * rounds] * len(procs)
            per_msg = [
                1e6 * (b[0] - a[0]) / n
                for a, b, n in zip(cpu0, cpu1, handled, strict=True)
                if a is not None and b is not None
            ]
            return FloorResult(
                pingpong_ms=np.array(chains[0].rtt_ms), chain3_ms=np.array(chains[1].rtt_ms),
                sizes=sizes, echo_cpu_us=float(np.median(per_msg)) if per_msg else float("nan"),
            )  # fmt: skip
    finally:
        priority_lib.restore(os.getpid())
        _stop(procs)


def _warm_up(chains: list[_Chain], procs: list[subprocess.Popen[bytes]]) -> None:
    """Until every chain answers (the echoes start and gossip links them), then 50 more pings."""
    deadline = time.monotonic() + 120.0
    for c in chains:
        seq = 0
        while not c.ping(seq, 0.2):
            seq += 1
            if any(p.poll() is not None for p in procs):
                raise BenchError("a zenoh echo process died during warm-up")
            if time.monotonic() > deadline:
                raise BenchError(f"zenoh floor: {c.name} never answered within 120 s")
        for i in range(50):
            c.ping(100 + i, 1.0)
            time.sleep(0.005)
        c.rtt_ms.clear()


if __name__ == "__main__":
    sys.exit(echo_main())
