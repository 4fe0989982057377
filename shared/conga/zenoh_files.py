"""The Zenoh configs of a deployed site, as plain dicts (``conga deploy`` writes them as JSON5).

Never Zenoh's defaults: every config names its mode, its endpoints (the router listens on one
address, its host's; a client connects to that one endpoint and listens on nothing), multicast
scouting and gossip off, and the client's connect behaviour (how long to wait for the router at
start-up, and how fast to reconnect after losing it). In a secured site every link is TLS with
mutual authentication (TLS 1.3, certificates of the site's CA), and the router carries the access
control of :mod:`conga.acl`. Shared memory is off (:data:`SHARED_MEMORY`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

CONNECT_TIMEOUT_MS = 30_000
"""A client waits this long for the router at start-up, then exits non-zero (systemd restarts it)."""
RETRY_INIT_MS = 200
RETRY_MAX_MS = 1_000
"""After losing the router a client tries again after 200 ms, then 400, 800, and every second."""
AGENT_LEASE_MS = 1_000
"""An agent's transport lease: the router drops a silent robot host (and its liveliness token: the
line treats it as lost) after this long. Not the 500 ms of a one-host run: a lossy Wi-Fi link
stalls TCP for a retransmission timeout or two (200 ms, then 400 ms) without being gone."""


SHARED_MEMORY: dict[str, Any] = {"enabled": False}
"""Zenoh's shared memory, off: its default (on, with ``transport_optimization`` moving any put of
3 KiB or more into a 16 MiB pool mapped lazily) made the first larger path message page-fault the
pool into the coordinator (a new ``app-1`` thread in ``shmem_fault``, ``perf`` on a realtime run),
a 10-17 ms stall in which every robot missed its frame. The fleet's messages are small and cross hosts."""


@dataclass(frozen=True, kw_only=True)
class TlsFiles:
    """A role's certificate files, by absolute path."""

    ca: str
    cert: str
    key: str


def endpoint(secure: bool, address: str, port: int) -> str:
    """The router's one endpoint (``tls/`` in a secured site)."""
    host = f"[{address}]" if ":" in address else address
    return f"{'tls' if secure else 'tcp'}/{host}:{port}"


def _scouting() -> dict[str, Any]:
    return {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def router_config(
    *, listen: str, tls: TlsFiles | None, access_control: dict[str, Any] | None
) -> dict[str, Any]:
    """The router: listens on ``listen`` only; with ``tls``, mutual TLS and the access control."""
    if (tls is None) != listen.startswith("tcp/"):
        raise ValueError(f"a {'tls' if tls else 'plain'} router cannot listen on {listen!r}")
    cfg: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": [listen], "exit_on_failure": True},
        "connect": {"endpoints": []},
        "scouting": _scouting(),
    }
    cfg["transport"] = {"shared_memory": dict(SHARED_MEMORY)}
    if tls is not None:
        cfg["transport"] |= {
            "link": {
                "tls": {
                    "root_ca_certificate": tls.ca,
                    "listen_certificate": tls.cert,
                    "listen_private_key": tls.key,
                    "enable_mtls": True,
                    "close_link_on_expiration": True,
                }
            }
        }
        if access_control is None:
            raise ValueError("a secured router needs its access control")
        cfg["access_control"] = access_control
    return cfg


def client_config(
    *, connect: str, tls: TlsFiles | None, lease_ms: int | None = None
) -> dict[str, Any]:
    """A client of the router: connects to ``connect`` only, listens on nothing."""
    if (tls is None) != connect.startswith("tcp/"):
        raise ValueError(f"a {'tls' if tls else 'plain'} client cannot connect to {connect!r}")
    cfg: dict[str, Any] = {
        "mode": "client",
        "connect": {
            "endpoints": [connect],
            "timeout_ms": CONNECT_TIMEOUT_MS,
            "exit_on_failure": True,
            "retry": {
                "period_init_ms": RETRY_INIT_MS,
                "period_max_ms": RETRY_MAX_MS,
                "period_increase_factor": 2,
            },
        },
        "listen": {"endpoints": []},
        "scouting": _scouting(),
    }
    link: dict[str, Any] = {}
    if tls is not None:
        link["tls"] = {
            "root_ca_certificate": tls.ca,
            "connect_certificate": tls.cert,
            "connect_private_key": tls.key,
            "enable_mtls": True,
            "verify_name_on_connect": True,
        }
    cfg["transport"] = {"shared_memory": dict(SHARED_MEMORY)}
    if lease_ms is not None:
        cfg["transport"]["link"] = {"tx": {"lease": lease_ms}}
    if link:
        cfg["transport"].setdefault("link", {}).update(link)
    return cfg


def to_json5(cfg: dict[str, Any], comment: str) -> str:
    """The config as a JSON5 file (JSON is JSON5) with a comment on top."""
    head = "".join(f"// {line}\n" for line in comment.splitlines())
    return head + json.dumps(cfg, indent=2) + "\n"
