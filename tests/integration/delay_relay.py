"""A TCP relay that delays every byte by a settable time, in both directions (this kernel has no
netem). Run by the multi-host test inside the base station's namespace:

    python delay_relay.py LISTEN_HOST LISTEN_PORT TARGET_HOST TARGET_PORT DELAY_MS

Starts with no delay; SIGUSR1 sets DELAY_MS, SIGUSR2 sets it back to zero. Each chunk read is
written on after its arrival time plus the delay (a FIFO per direction, so the order holds).
When either side closes, both are closed, so a client sees its link go as it would without the
relay. Prints READY once listening; on SIGTERM, to stderr, how many chunks it delayed and by how much.
"""

from __future__ import annotations

import contextlib
import queue
import signal
import socket
import sys
import threading
import time

_delay_s = 0.0
_held = {"chunks": 0, "held_s": 0.0}  # chunks written with a delay, and their total hold


def _pump(src: socket.socket, dst: socket.socket, done: threading.Event) -> None:
    chunks: queue.Queue[tuple[float, bytes, float]] = queue.Queue()

    def read() -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                delay = _delay_s
                chunks.put((time.monotonic() + delay, data, delay))
        except OSError:
            pass
        chunks.put((0.0, b"", 0.0))

    def write() -> None:
        try:
            while True:
                due, data, delay = chunks.get()
                if not data:
                    break
                wait = due - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                dst.sendall(data)
                if delay > 0:
                    _held["chunks"] += 1
                    _held["held_s"] += time.monotonic() - (due - delay)
        except OSError:
            pass
        done.set()

    threading.Thread(target=read, daemon=True).start()
    threading.Thread(target=write, daemon=True).start()


def _serve(client: socket.socket, target: tuple[str, int]) -> None:
    try:
        upstream = socket.create_connection(target, timeout=5.0)
    except OSError:
        client.close()
        return
    upstream.settimeout(None)
    for s in (client, upstream):
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    done = threading.Event()
    _pump(client, upstream, done)
    _pump(upstream, client, done)
    done.wait()
    for s in (client, upstream):
        with contextlib.suppress(OSError):
            s.shutdown(socket.SHUT_RDWR)
        s.close()


def main() -> int:
    host, port, thost, tport, delay_ms = sys.argv[1:6]
    on_s = float(delay_ms) / 1000.0

    def set_delay(value: float) -> None:
        global _delay_s
        _delay_s = value

    signal.signal(signal.SIGUSR1, lambda *_: set_delay(on_s))
    signal.signal(signal.SIGUSR2, lambda *_: set_delay(0.0))

    def report(*_: object) -> None:
        n = _held["chunks"]
        mean_ms = _held["held_s"] / n * 1e3 if n else 0.0
        print(f"delayed {n} chunks, held {mean_ms:.1f} ms on average", file=sys.stderr, flush=True)
        sys.exit(0)

    signal.signal(signal.SIGTERM, report)
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind((host, int(port)))
    server.listen(8)
    print("READY", flush=True)
    while True:
        client, _ = server.accept()
        threading.Thread(target=_serve, args=(client, (thost, int(tport))), daemon=True).start()


if __name__ == "__main__":
    sys.exit(main())
