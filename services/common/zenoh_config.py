"""Zenoh sessions of every service: explicit endpoints, no multicast scouting, ever.

A :class:`BusConfig` says where a process listens and what it connects to. Without a config file
every endpoint must be ``tcp/127.0.0.1:PORT`` (this machine's loopback); a deployment across hosts
passes the JSON5 config that ``conga deploy`` wrote for the host (``--zenoh-config``), whose
endpoints it lists explicitly.
"""

from __future__ import annotations

import json
import socket
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import zenoh

DEPLOY_DIR = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
LOOPBACK = "127.0.0.1"
MODES = ("peer", "router", "client")


class BusError(RuntimeError):
    """A bus configuration that would leave loopback, or a session that could not open."""


def endpoint(port: int, host: str = LOOPBACK) -> str:
    if not 0 < port < 65536:
        raise BusError(f"port must be in 1..65535, got {port}")
    return f"tcp/{host}:{port}"


def free_ports(n: int) -> list[int]:
    """``n`` distinct free TCP ports on 127.0.0.1 (held open together so they differ)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind((LOOPBACK, 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


@dataclass(frozen=True, kw_only=True)
class BusConfig:
    """Where a process listens and what it connects to; explicit loopback endpoints only."""

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    allow_non_loopback: bool = False
    # Transport lease: how long the others keep this process "alive" after it stops answering (a
    # hung process; a killed one is seen at once when its sockets close). None: the config file's.
    lease_ms: int | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise BusError(f"zenoh mode must be one of {MODES}, got {self.mode!r}")
        if self.lease_ms is not None and not 50 <= self.lease_ms <= 60_000:
            raise BusError(f"lease_ms must be in 50..60000, got {self.lease_ms}")
        if not self.allow_non_loopback:
            for ep in (*self.listen, *self.connect):
                if not ep.startswith(f"tcp/{LOOPBACK}:"):
                    raise BusError(
                        f"endpoint {ep!r} is not tcp/{LOOPBACK}:PORT; this deployment is "
                        "loopback-only (pass a config file for multi-host)"
                    )

    def to_zenoh(self) -> zenoh.Config:
        path = self.config_file or DEPLOY_DIR / f"{self.mode}.json5"
        try:
            config = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own ZError for unreadable / invalid files
            raise BusError(f"cannot load zenoh config {path}: {exc}") from exc
        config.insert_json5("mode", json.dumps(self.mode))
        config.insert_json5("scouting/multicast/enabled", "false")
        if self.listen or self.mode != "client":
            config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.lease_ms is not None:
            config.insert_json5("transport/link/tx/lease", str(self.lease_ms))
        return config

    @classmethod
    def from_args(
        cls, listen: Iterable[str], connect: Iterable[str], mode: str = "peer"
    ) -> BusConfig:
        return cls(mode=mode, listen=tuple(listen), connect=tuple(connect))


def open_session(cfg: BusConfig) -> zenoh.Session:
    """Open a session (use it as a context manager so declared callbacks end with it)."""
    try:
        return zenoh.open(cfg.to_zenoh())
    except zenoh.ZError as exc:
        raise BusError(f"cannot open zenoh session ({cfg}): {exc}") from exc
