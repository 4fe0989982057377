"""A site's host plan (who runs where, with which command and unit) and its Zenoh configs."""

from __future__ import annotations

from pathlib import Path

import pytest

from conga import acl, hostplan, zenoh_files
from conga.scenario import ScenarioError, load, parse

EXAMPLE = Path(__file__).resolve().parents[2] / "deploy" / "sites" / "example.toml"
PATHS = hostplan.Paths(out="/srv/site", certs="/srv/certs", install_dir="/opt/robot-conga")
TLS = zenoh_files.TlsFiles(ca="/c/ca.pem", cert="/c/x.pem", key="/c/x.key")


def test_example_site_host_plan() -> None:
    plans = {p.name: p for p in hostplan.host_plans(load(EXAMPLE))}
    assert list(plans) == ["base", "mocap", "tb1-pi", "tb2-pi", "tb3-pi", "tb4-pi"]
    base = plans["base"]
    assert base.roles == ("router", "coordinator", "teleop", "observer")
    assert base.units == ("conga-router.service", "conga-coordinator.service",
                          "conga-teleop.service")  # fmt: skip
    assert plans["mocap"].units == ("conga-localisation.service",)
    assert plans["tb3-pi"].roles == ("agent-tb3",)
    assert plans["tb3-pi"].units == ("conga-agent@tb3.service",)
    assert hostplan.router_address(load(EXAMPLE)) == "10.0.0.1"


def test_commands_name_every_file_by_absolute_path() -> None:
    argv = hostplan.command("agent-tb2", PATHS, run_id="example")
    assert argv[:3] == ["/opt/robot-conga/.venv/bin/python", "-m", "services.robot_agent"]
    assert argv[3] == "/srv/site/scenario.toml"
    assert argv[argv.index("--zenoh-config") + 1] == "/srv/site/agent-tb2.json5"
    assert argv[argv.index("--robot") + 1] == "tb2"
    assert argv[argv.index("--clock") + 1] == "realtime"
    router = hostplan.command("router", PATHS, run_id="x")
    assert router[2:] == ["services.cli", "router", "--config", "/srv/site/router.json5"]
    assert hostplan.command("sim", PATHS, run_id="x")[2] == "services.mocap_sim"
    with pytest.raises(ValueError, match="runs no process"):
        hostplan.command("observer", PATHS, run_id="x")
    with pytest.raises(ValueError, match="absolute"):
        hostplan.Paths(out="site", certs="/c", install_dir="/opt")


def test_unit_files() -> None:
    units = hostplan.unit_files(load(EXAMPLE), PATHS)
    assert set(units) == {"conga-router.service", "conga-coordinator.service",
                          "conga-teleop.service", "conga-localisation.service",
                          "conga-agent@.service"}  # fmt: skip
    for text in units.values():
        assert "Restart=on-failure" in text and "User=conga" in text
        assert "WorkingDirectory=/opt/robot-conga" in text and "WantedBy=multi-user.target" in text
    agent = units["conga-agent@.service"]
    assert "--robot %i" in agent and "/srv/site/agent-%i.json5" in agent
    assert "ExecStart=/opt/robot-conga/.venv/bin/python -m services.cli router --config " \
           "/srv/site/router.json5\n" in units["conga-router.service"]  # fmt: skip


def site(**deploy: object) -> dict[str, object]:
    return {
        "fleet": {"spacing_m": 1.0, "speed_mps": 0.18},
        "robots": [{"id": "tb1"}],
        "deploy": deploy,
        "hosts": [
            {"name": "base", "address": "base.lan", "services": ["router", "coordinator",
                                                               "teleop", "sim"]},
            {"name": "tb1-pc", "address": "10.0.0.11", "robots": ["tb1"]},
        ],
    }  # fmt: skip


def test_sites_that_cannot_be_deployed_fail_fast() -> None:
    with pytest.raises(ScenarioError, match="lists no hosts"):
        hostplan.check_deployable(parse({"fleet": {"spacing_m": 1.0, "speed_mps": 0.1},
                                         "robots": [{"id": "a"}]}))  # fmt: skip
    ros = site()
    ros["robots"] = [{"id": "tb1", "driver": "ros2"}]
    ros["localisation"] = {"source": "motioncapture"}
    hosts = ros["hosts"]
    assert isinstance(hosts, list)
    hosts[0]["services"] = ["router", "coordinator", "teleop", "localisation"]
    with pytest.raises(ScenarioError, match="needs endpoint"):
        hostplan.check_deployable(parse(ros))
    ros["robots"] = [{"id": "tb1", "driver": "ros2", "endpoint": "tcp/127.0.0.1:7447"}]
    hostplan.check_deployable(parse(ros))
    insecure = dict(ros, robots=[{"id": "tb1", "driver": "ros2"}], deploy={"secure": False})
    hostplan.check_deployable(parse(insecure))  # its ROS 2 topics may cross the open router


def test_router_config_listens_on_one_tls_endpoint_with_mutual_tls() -> None:
    ep = zenoh_files.endpoint(True, "10.0.0.1", 7447)
    assert ep == "tls/10.0.0.1:7447"
    assert zenoh_files.endpoint(False, "fd00::1", 7447) == "tcp/[fd00::1]:7447"
    cfg = zenoh_files.router_config(listen=ep, tls=TLS, access_control={"enabled": True})
    assert cfg["mode"] == "router"
    assert cfg["listen"]["endpoints"] == ["tls/10.0.0.1:7447"]  # no plaintext listener
    assert cfg["connect"]["endpoints"] == []
    assert cfg["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    tls = cfg["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == "/c/ca.pem"
    assert (tls["listen_certificate"], tls["listen_private_key"]) == ("/c/x.pem", "/c/x.key")
    assert cfg["access_control"] == {"enabled": True}
    with pytest.raises(ValueError, match="cannot listen"):
        zenoh_files.router_config(listen="tcp/10.0.0.1:7447", tls=TLS, access_control={})
    with pytest.raises(ValueError, match="access control"):
        zenoh_files.router_config(listen=ep, tls=TLS, access_control=None)
    assert cfg["transport"]["shared_memory"] == {"enabled": False}
    open_cfg = zenoh_files.router_config(listen="tcp/10.0.0.1:7447", tls=None, access_control=None)
    assert open_cfg["transport"] == {"shared_memory": {"enabled": False}}
    assert "access_control" not in open_cfg


def test_client_config_connects_to_the_router_only() -> None:
    cfg = zenoh_files.client_config(connect="tls/10.0.0.1:7447", tls=TLS, lease_ms=1000)
    assert cfg["mode"] == "client"
    assert cfg["listen"]["endpoints"] == []
    c = cfg["connect"]
    assert c["endpoints"] == ["tls/10.0.0.1:7447"]
    assert c["timeout_ms"] == zenoh_files.CONNECT_TIMEOUT_MS and c["exit_on_failure"] is True
    assert c["retry"]["period_max_ms"] == zenoh_files.RETRY_MAX_MS
    assert cfg["scouting"]["multicast"]["enabled"] is False
    link = cfg["transport"]["link"]
    assert link["tx"]["lease"] == 1000
    assert link["tls"]["enable_mtls"] is True and link["tls"]["verify_name_on_connect"] is True
    assert link["tls"]["connect_certificate"] == "/c/x.pem"
    assert cfg["transport"]["shared_memory"] == {"enabled": False}
    plain = zenoh_files.client_config(connect="tcp/10.0.0.1:7447", tls=None)
    assert plain["transport"] == {"shared_memory": {"enabled": False}}
    with pytest.raises(ValueError, match="cannot connect"):
        zenoh_files.client_config(connect="tcp/10.0.0.1:7447", tls=TLS)


def test_observer_sits_with_the_viewer_or_the_router() -> None:
    hosts = hostplan.role_hosts(load(EXAMPLE))
    assert hosts[acl.OBSERVER].name == "base" and hosts["localisation"].name == "mocap"
    plain = hostplan.role_hosts(parse(site()))
    assert plain[acl.OBSERVER].name == "base" and plain["agent-tb1"].address == "10.0.0.11"


def test_every_host_gets_the_site_tcp_retransmission_floor() -> None:
    text = hostplan.sysctl_text(load(EXAMPLE))
    settings = [ln for ln in text.splitlines() if ln and not ln.startswith("#")]
    assert settings == ["net.ipv4.tcp_rto_min_us = 20000"]  # the default: 20 ms, not Linux's 200
    tuned = parse(site(tcp_rto_min_ms=7.5))
    assert "net.ipv4.tcp_rto_min_us = 7500\n" in hostplan.sysctl_text(tuned)
    for bad in (0.5, 250, "20ms"):
        with pytest.raises(ScenarioError, match=r"\[deploy\] tcp_rto_min_ms"):
            parse(site(tcp_rto_min_ms=bad))
