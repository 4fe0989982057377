"""How long a lossy link holds a TCP stream back, at Linux's retransmission floor and at the
site's (``[deploy] tcp_rto_min_ms``, ``conga deploy``'s ``sysctl/99-robot-conga.conf``).

    sudo .venv/bin/python tests/integration/tcp_stall.py [SECONDS] [LOSS_PERCENT]

Builds a two-host LAN of network namespaces (``netlab``: only inside them, removed at the end),
drops ``LOSS_PERCENT`` % of the packets each way on one host's link (nft), and streams 300-byte
messages at 360 per second (a robot's frames, references and odometry at 120 Hz) over one
TCP connection with ``TCP_NODELAY``, as Zenoh's link does, for ``SECONDS`` per floor. The
receiver notes every gap between arrivals; the table gives, per floor, the gaps longer than an
agent's frame budget and than its 250 ms watchdog. Both floors run in the same invocation, one
after the other, with the load and the CPU steal in the header (a benchmark, not a test: the
figures are the README's).
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parents[1]))

from netlab import BASE_ADDRESS, Lan  # noqa: E402

from services.bench.procstat import StealMeter  # noqa: E402
from services.bench.table import load_text  # noqa: E402

PORT = 19999
RATE_HZ = 360
HOST, ADDRESS = "robot", "10.77.0.21"


def _receive(seconds: float) -> None:
    """Child: accept one stream and print the gaps (ms) between arrivals, one per line."""
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind((ADDRESS, PORT))
    srv.listen(1)
    conn, _ = srv.accept()
    conn.settimeout(seconds + 10.0)
    last, gaps = None, []
    while True:
        data = conn.recv(65536)
        if not data:
            break
        now = time.monotonic()
        if last is not None:
            gaps.append((now - last) * 1e3)
        last = now
    print("\n".join(f"{g:.2f}" for g in gaps))


def _send(seconds: float) -> None:
    """Child: stream 300-byte messages at ``RATE_HZ`` for ``seconds``."""
    conn = socket.create_connection((ADDRESS, PORT), timeout=10.0)
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    period, start = 1.0 / RATE_HZ, time.monotonic()
    k = 0
    while time.monotonic() - start < seconds:
        conn.sendall(b"x" * 300)
        k += 1
        time.sleep(max(0.0, start + k * period - time.monotonic()))
    conn.close()


def _one(lan: Lan, seconds: float, floor_us: int) -> list[float]:
    for host in lan.hosts:  # both ends' kernels retransmit (data one way, acks the other)
        subprocess.run([*lan.exec_prefix(host), "sysctl", "-q", f"net.ipv4.tcp_rto_min_us={floor_us}"],
                       check=True)  # fmt: skip
    me = [sys.executable, __file__]
    rx = subprocess.Popen([*lan.exec_prefix(HOST), *me, "--receive", str(seconds)],
                          stdout=subprocess.PIPE, text=True)  # fmt: skip
    time.sleep(0.5)
    subprocess.run([*lan.exec_prefix(lan.base), *me, "--send", str(seconds)], check=True)
    out, _ = rx.communicate(timeout=seconds + 30.0)
    return [float(x) for x in out.split()]


def main(seconds: float, loss: int) -> None:
    lan = Lan()
    lan.up({HOST: ADDRESS})
    steal = StealMeter()
    try:
        lan.loss(HOST, loss)
        rows = []
        for floor_us in (200_000, 20_000):
            gaps = _one(lan, seconds, floor_us)
            rows.append((floor_us, gaps))
        dropped = lan.dropped(HOST, "loss")
    finally:
        errors = lan.down()
    print(f"TCP through {loss} % loss each way ({BASE_ADDRESS} -> {ADDRESS}), {RATE_HZ} messages/s "
          f"for {seconds:g} s per floor; nft dropped {dropped} packets; {load_text()}, "
          f"CPU steal {steal.percent():.1f} % during it")  # fmt: skip
    print()
    print(
        "| retransmission floor | reads | gaps > 50 ms | > 100 ms | > 250 ms (watchdog) | longest |"
    )
    print("|---|---|---|---|---|---|")
    for floor_us, gaps in rows:
        over = [sum(g > ms for g in gaps) for ms in (50, 100, 250)]
        print(f"| {floor_us / 1000:g} ms | {len(gaps) + 1} | {over[0]} | {over[1]} | {over[2]} | "
              f"{max(gaps):.0f} ms |")  # fmt: skip
    if errors:
        raise SystemExit(f"namespaces not removed: {errors}")


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] in ("--receive", "--send"):
        (_receive if sys.argv[1] == "--receive" else _send)(float(sys.argv[2]))
    else:
        main(float(sys.argv[1]) if len(sys.argv) > 1 else 30.0,
             int(sys.argv[2]) if len(sys.argv) > 2 else 5)  # fmt: skip
