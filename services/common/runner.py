"""The shared shape of every service process: common arguments, a loop object, a clean stop.

A service is a loop object with ``start()``, ``step(timeout_s) -> bool`` and ``close()``.
:func:`run_service` parses the common arguments, opens the zenoh session (``with``: declared
callbacks die with it) and the Rerun stream, turns SIGINT/SIGTERM into a clean stop, always calls
``close()`` (which leaves the world safe: an agent sends a zero command, teleop sends stop) and
returns the exit code.
"""

from __future__ import annotations

import argparse
import faulthandler
import gc
import logging
import signal
import sys
import threading
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Protocol

import zenoh

from conga.keys import DEFAULT_FLEET
from conga.scenario import CLOCKS, Scenario, ScenarioError, load
from services.common.stall_dump import StallDump
from services.common.zenoh_config import BusConfig, BusError, open_session
from services.telemetry import Telemetry

log = logging.getLogger(__name__)
STOP_DUMP_S = 10.0
"""After a stop signal, a process still alive this long dumps every thread's stack to its log."""


class Service(Protocol):
    def start(self) -> None: ...

    def step(self, timeout_s: float) -> bool:
        """Do one round of work (waiting at most ``timeout_s`` for input); False when finished."""
        ...

    def close(self) -> None: ...


@dataclass(frozen=True, kw_only=True)
class ServiceArgs:
    process: str
    scenario: Scenario
    scenario_path: Path
    run_dir: Path
    run_id: str
    fleet: str
    bus: BusConfig
    clock: str
    duration_s: float
    viewer_url: str | None
    extra: argparse.Namespace


def common_parser(prog: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("scenario", type=Path, help="scenario TOML file")
    p.add_argument("--run-dir", type=Path, default=Path("runs/adhoc"), help="where logs go")
    p.add_argument("--run-id", default="adhoc", help="Rerun recording id shared by the run")
    p.add_argument("--fleet", default=DEFAULT_FLEET, help="fleet id (key prefix)")
    p.add_argument("--listen", action="append", default=[], help="zenoh endpoint to listen on")
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        help="zenoh endpoint to connect to (the launcher's hub, or a router: with --mode client)",
    )
    p.add_argument(
        "--mode",
        choices=("peer", "client"),
        default=None,
        help="zenoh mode (default peer; client to join a router, nothing listens then)",
    )
    p.add_argument("--zenoh-config", type=Path, default=None, help="JSON5 config file override")
    p.add_argument(
        "--lease-ms", type=int, default=None, help="zenoh transport lease (hung-peer detection)"
    )
    p.add_argument("--clock", choices=CLOCKS, default=None, help="override [run] clock")
    p.add_argument("--duration", type=float, default=None, help="override [run] duration_s")
    p.add_argument("--viewer-url", default=None, help="also stream to a Rerun viewer at this URL")
    p.add_argument("--no-rrd", action="store_true", help="do not write an .rrd file")
    p.add_argument(
        "--incarnation",
        type=int,
        default=0,
        help="restart count (a restarted process writes <name>-r<N>.rrd, not over the first one)",
    )
    p.add_argument("--log-level", default="INFO")
    return p


def parse_common(process: str, ns: argparse.Namespace) -> ServiceArgs:
    scenario = load(ns.scenario)
    clock = ns.clock or scenario.run.clock
    duration = scenario.run.duration_s if ns.duration is None else ns.duration
    if not duration > 0:
        raise ScenarioError(f"--duration must be > 0, got {duration}")
    bus = BusConfig(
        mode=ns.mode,
        listen=tuple(ns.listen),
        connect=tuple(ns.connect),
        config_file=ns.zenoh_config,
        lease_ms=ns.lease_ms,
    )
    return ServiceArgs(
        process=process,
        scenario=scenario,
        scenario_path=ns.scenario,
        run_dir=ns.run_dir,
        run_id=ns.run_id,
        fleet=ns.fleet,
        bus=bus,
        clock=clock,
        duration_s=duration,
        viewer_url=ns.viewer_url,
        extra=ns,
    )


Factory = Callable[[ServiceArgs, zenoh.Session, Telemetry], Service]


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def _signals_off_the_loop(stopping: Callable[[int], None]) -> Callable[[], None]:
    """Take SIGTERM / SIGINT on a thread of their own, never on the loop's (main) thread.

    A signal handled while the loop waits in ``SimpleQueue.get(timeout)`` can turn that wait
    into one without end: CPython 3.11 recomputes the remaining timeout after the interruption
    and a negative one means "forever" (an agent, stopped by the launcher, sat in its inbox's
    wait until killed 15 s later; the stacks in its log showed it). So the stop signals are
    blocked here, before any other thread starts (zenoh's and rerun's inherit the mask), and a
    thread waits for them with ``sigwait``. The Python handlers stay installed for a thread that
    started earlier without the mask: the kernel may hand the signal to it, and then Python runs
    the handler on the main thread between bytecodes, without interrupting its wait.
    """
    old = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    done = threading.Event()

    def wait() -> None:
        while True:
            signum = signal.sigwait(STOP_SIGNALS)
            if done.is_set():
                return
            stopping(signum)

    waiter = threading.Thread(target=wait, name="stop-signals", daemon=True)
    waiter.start()

    def restore() -> None:
        """Back as before (a service run in-process, e.g. by a test): the waiter ends, the
        thread's mask is restored."""
        done.set()
        if waiter.ident is not None:
            signal.pthread_kill(waiter.ident, signal.SIGTERM)  # to that thread: its sigwait
        waiter.join(1.0)
        signal.pthread_sigmask(signal.SIG_SETMASK, old)

    return restore


def run_service(
    process: str | Callable[[argparse.Namespace], str],
    parser: argparse.ArgumentParser,
    factory: Factory,
    argv: Sequence[str] | None = None,
) -> int:
    ns = parser.parse_args(argv)
    name = process(ns) if callable(process) else process
    if ns.incarnation:
        name = f"{name}-r{ns.incarnation}"
    logging.basicConfig(
        level=getattr(logging, str(ns.log_level).upper(), logging.INFO),
        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        args = parse_common(name, ns)
    except (ScenarioError, BusError) as exc:
        log.error("%s", exc)
        return 2
    stop = threading.Event()
    faulthandler.enable()  # a crash in native code (zenoh, rerun, pybullet) leaves its stacks too
    stall = StallDump()  # a loop that stops coming round leaves its stacks too

    def stopping(signum: int) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()
        # The launcher kills a child that has not exited 15 s after SIGTERM; should this one
        # hang on its way out, every thread's stack is in its log by then.
        stall.stopping(STOP_DUMP_S)

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stopping(signum)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    restore_signals = _signals_off_the_loop(stopping)
    try:
        args.run_dir.mkdir(parents=True, exist_ok=True)
        rrd = None if ns.no_rrd else args.run_dir / f"{name}.rrd"
        telemetry = Telemetry(
            run_id=args.run_id, process=name, rrd_path=rrd, viewer_url=args.viewer_url
        )
        code = 0
        try:
            with open_session(args.bus) as session:
                service = factory(args, session, telemetry)
                _freeze_start_up()  # before start(): nobody counts on this process yet
                try:
                    service.start()
                    while not stop.is_set():
                        stall.tick()
                        if not service.step(0.05):
                            break
                finally:
                    stall.close()
                    service.close()
        except BusError as exc:
            log.error("%s", exc)
            code = 2
        except Exception:  # a crash must still flush telemetry and give a non-zero exit code
            log.error("crashed:\n%s", traceback.format_exc())
            code = 1
        finally:
            gc.unfreeze()  # in-process (a test): its later objects are collected as before
            telemetry.close()
        return code
    finally:
        restore_signals()


def _freeze_start_up() -> None:
    """Everything alive once the service is built (modules, scipy, rerun, the scenario, the
    cores) moves to the collector's permanent generation: a full (generation 2) collection then
    walks only what the loop made since, not every object of the imports. A full collection of
    the coordinator took 46-58 ms in the middle of a realtime run (every robot lost 4 frames'
    references at once); see the README's Performance section. Done before ``start()``, which
    declares the process's liveliness: the one collection here (47-55 ms for the imports and the
    scenario alone, idle machine) must not stall a fleet that already counts on this process."""
    gc.collect()
    gc.freeze()
    log.debug("%d objects frozen before start", gc.get_freeze_count())
