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

from conga.zenoh_files import SHARED_MEMORY

DEPLOY_DIR = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
LOOPBACK = "127.0.0.1"
MODES = ("peer", "router", "client")
WILDCARD_HOSTS = frozenset({"", "0.0.0.0", "[::]", "::", "*"})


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
    """Where a process listens and what it connects to, explicitly.

    Without ``config_file`` the mode is ``peer`` unless given; a process listens only on the
    explicit addresses given (never every interface: ``tcp/127.0.0.1:PORT`` on one machine, a
    base station's LAN address for ``conga router``) and connects to the explicit ``tcp/`` or
    ``tls/`` endpoints given (a router on another host: ``--connect tcp/10.0.0.1:7447 --mode
    client``). With a
    ``config_file`` (what ``conga deploy`` writes for a host) the file decides, and the other
    fields override it only where given. Multicast scouting is always off.
    """

    mode: str | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    # Transport lease: how long the others keep this process "alive" after it stops answering (a
    # hung process; a killed one is seen at once when its sockets close). None: the config file's.
    lease_ms: int | None = None

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise BusError(f"zenoh mode must be one of {MODES}, got {self.mode!r}")
        if self.lease_ms is not None and not 50 <= self.lease_ms <= 60_000:
            raise BusError(f"lease_ms must be in 50..60000, got {self.lease_ms}")
        if self.mode == "client" and self.listen:
            raise BusError(f"a client listens on nothing; got listen {list(self.listen)}")
        for ep in self.connect:
            if not ep.startswith(("tcp/", "tls/")) or ":" not in ep.split("/", 1)[-1]:
                raise BusError(f"connect endpoint {ep!r} is not tcp/HOST:PORT or tls/HOST:PORT")
        for ep in self.listen:
            if not ep.startswith(("tcp/", "tls/")) or ":" not in ep.split("/", 1)[-1]:
                raise BusError(f"listen endpoint {ep!r} is not tcp/HOST:PORT or tls/HOST:PORT")
            host = ep.split("/", 1)[1].rsplit(":", 1)[0]
            if host in WILDCARD_HOSTS:
                raise BusError(
                    f"listen endpoint {ep!r} listens on every interface; name the one address "
                    f"to listen on (tcp/{LOOPBACK}:PORT on this machine)"
                )

    @property
    def effective_mode(self) -> str:
        return self.mode or "peer"

    def to_zenoh(self) -> zenoh.Config:
        path = self.config_file or DEPLOY_DIR / f"{self.effective_mode}.json5"
        try:
            config = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own ZError for unreadable / invalid files
            raise BusError(f"cannot load zenoh config {path}: {exc}") from exc
        if self.mode is not None or self.config_file is None:
            config.insert_json5("mode", json.dumps(self.effective_mode))
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("transport/shared_memory", json.dumps(SHARED_MEMORY))
        own = self.config_file is None and self.effective_mode != "client"
        if own or self.listen:  # a client of ours listens on nothing, a host file decides itself
            config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.config_file is None or self.connect:
            config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.lease_ms is not None:
            config.insert_json5("transport/link/tx/lease", str(self.lease_ms))
        return config

    @classmethod
    def from_args(
        cls, listen: Iterable[str], connect: Iterable[str], mode: str | None = None
    ) -> BusConfig:
        return cls(mode=mode, listen=tuple(listen), connect=tuple(connect))


def open_session(cfg: BusConfig) -> zenoh.Session:
    """Open a session (use it as a context manager so declared callbacks end with it)."""
    try:
        return zenoh.open(cfg.to_zenoh())
    except zenoh.ZError as exc:
        raise BusError(f"cannot open zenoh session ({cfg}): {exc}") from exc


def open_client_session(endpoint: str) -> zenoh.Session:
    """A client session to one explicit endpoint (e.g. a robot's own rmw_zenohd router), no
    scouting; use it as a context manager or close it."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("client"))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/shared_memory", json.dumps(SHARED_MEMORY))
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise BusError(f"cannot open a zenoh session to {endpoint}: {exc}") from exc
