"""Every session of ours runs without zenoh's shared memory (see conga.zenoh_files.SHARED_MEMORY)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh

from conga import zenoh_files
from services.common.zenoh_config import DEPLOY_DIR, BusConfig

FILES = sorted(DEPLOY_DIR.glob("*.json5"))


def test_zenohs_own_default_is_shared_memory_on() -> None:
    """Why the configs say it: the default would move puts of 3 KiB or more into a pool."""
    default = json.loads(zenoh.Config().get_json("transport/shared_memory"))
    assert default["enabled"] is True and default["transport_optimization"]["enabled"] is True


@pytest.mark.parametrize("path", FILES, ids=[p.name for p in FILES])
def test_the_shipped_configs_turn_shared_memory_off(path: Path) -> None:
    cfg = zenoh.Config.from_file(str(path))
    assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is False


@pytest.mark.parametrize(
    "bus",
    [
        BusConfig(listen=("tcp/127.0.0.1:7000",)),
        BusConfig(mode="client", connect=("tcp/127.0.0.1:7000",)),
        BusConfig(mode="router", listen=("tcp/127.0.0.1:7000",)),
        BusConfig(config_file=DEPLOY_DIR / "peer.json5", connect=("tcp/127.0.0.1:7001",)),
    ],
    ids=["peer", "client", "router", "file"],
)
def test_every_session_config_has_shared_memory_off(bus: BusConfig, tmp_path: Path) -> None:
    assert bus.to_zenoh().get_json("transport/shared_memory/enabled") == "false"
    # A host file that forgot it (or says otherwise) is overridden too.
    loose = tmp_path / "host.json5"
    loose.write_text(
        json.dumps({"mode": "peer", "transport": {"shared_memory": {"enabled": True}}})
    )
    assert BusConfig(config_file=loose).to_zenoh().get_json("transport/shared_memory/enabled") == (
        "false"
    )


def test_deployed_configs_turn_it_off() -> None:
    tls = zenoh_files.TlsFiles(ca="/c/ca.pem", cert="/c/x.pem", key="/c/x.key")
    for cfg in (
        zenoh_files.router_config(listen="tcp/10.0.0.1:7447", tls=None, access_control=None),
        zenoh_files.client_config(connect="tls/10.0.0.1:7447", tls=tls, lease_ms=1000),
    ):
        parsed = zenoh.Config.from_json5(json.dumps(cfg))
        assert parsed.get_json("transport/shared_memory/enabled") == "false"
