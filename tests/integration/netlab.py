"""A LAN of Linux network namespaces for the multi-host test, made and removed by the test.

One namespace per host (names carry the test's PID, so parallel runs never meet); the base
station's holds a bridge with the LAN's first address, and every other host hangs off it by a
veth pair (``eth0`` inside the host). Addresses exist only inside these namespaces. Faults are
nftables rules dropping on the *receiving* side (the input hook: a drop on output would hand the
sender EPERM instead of a silent loss): ``loss(host, percent)`` on the host's link in both
directions, ``partition(host)`` for everything; ``heal(host)`` removes them.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

SUBNET = "10.77.0"
BASE_ADDRESS = f"{SUBNET}.1"


class NetlabError(RuntimeError):
    """The namespaces, links or rules could not be made (with the command's own message)."""


def run(*argv: str, stdin: str | None = None) -> str:
    done = subprocess.run(argv, input=stdin, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise NetlabError(f"`{' '.join(argv)}` failed ({done.returncode}): {done.stderr.strip()}")
    return done.stdout


def require_tools() -> None:
    """Fail with a message a person can act on when this machine cannot build the LAN."""
    if os.geteuid() != 0:
        raise NetlabError("network namespaces need root (CI runs as root)")
    for tool, package in (("ip", "iproute2"), ("nft", "nftables")):
        if shutil.which(tool) is None:
            raise NetlabError(f"`{tool}` not found: apt-get install -y {package}")


@dataclass
class Lan:
    tag: str = field(default_factory=lambda: f"cg{os.getpid()}")
    base: str = "base"
    hosts: dict[str, str] = field(default_factory=dict)
    """Host name -> its address (the base included)."""
    _made: list[str] = field(default_factory=list)

    def ns(self, host: str) -> str:
        return f"{self.tag}-{host}"

    def exec_prefix(self, host: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns(host)]

    def _add_ns(self, host: str) -> str:
        ns = self.ns(host)
        run("ip", "netns", "add", ns)
        self._made.append(ns)
        run("ip", "-n", ns, "link", "set", "lo", "up")
        return ns

    def up(self, hosts: dict[str, str]) -> None:
        """Namespaces for the base (the bridge, ``BASE_ADDRESS``) and each host (name -> address
        in ``SUBNET``.0/24)."""
        require_tools()
        base = self._add_ns(self.base)
        run("ip", "-n", base, "link", "add", "br0", "type", "bridge")
        run("ip", "-n", base, "addr", "add", f"{BASE_ADDRESS}/24", "dev", "br0")
        run("ip", "-n", base, "link", "set", "br0", "up")
        self.hosts[self.base] = BASE_ADDRESS
        for host, address in hosts.items():
            ns = self._add_ns(host)
            run("ip", "-n", base, "link", "add", host, "type", "veth", "peer", "name", "eth0",
                "netns", ns)  # fmt: skip
            run("ip", "-n", base, "link", "set", host, "master", "br0", "up")
            run("ip", "-n", ns, "addr", "add", f"{address}/24", "dev", "eth0")
            run("ip", "-n", ns, "link", "set", "eth0", "up")
            self.hosts[host] = address

    def down(self) -> list[str]:
        """Remove every namespace made (their veths go with them); the errors, if any."""
        errors = []
        for ns in reversed(self._made):
            try:
                run("ip", "netns", "delete", ns)
            except NetlabError as exc:
                errors.append(str(exc))
        self._made.clear()
        return errors

    def left_over(self) -> list[str]:
        names = run("ip", "netns", "list")
        return [line.split()[0] for line in names.splitlines() if line.startswith(self.tag)]

    def sysctl(self, conf: Path) -> None:
        """Every host applies a sysctl.d file, as a deployed host does at boot (the settings of
        ``net.ipv4`` are each namespace's own)."""
        for host in self.hosts:
            run(*self.exec_prefix(host), "sysctl", "-q", "-p", str(conf))

    # --- faults ----------------------------------------------------------------------------

    def nft(self, host: str, script: str) -> None:
        run(*self.exec_prefix(host), "nft", "-f", "-", stdin=script)

    def _drop(self, host: str, table: str, rule_host: str, rule_base: str) -> None:
        for where, rule in ((host, rule_host), (self.base, rule_base)):
            self.nft(where, _chain(table, "filter", "input", 0, rule))

    def loss(self, host: str, percent: int) -> None:
        """Drop ``percent`` % of the packets to and from ``host`` (each way, at random)."""
        rnd = f"numgen random mod 100 < {percent} counter drop"
        self._drop(host, "loss", f'iifname "eth0" {rnd}', f"ip saddr {self.hosts[host]} {rnd}")

    def partition(self, host: str) -> None:
        """Cut ``host`` off: every packet to or from it is dropped, silently."""
        self._drop(
            host, "cut", 'iifname "eth0" counter drop', f"ip saddr {self.hosts[host]} counter drop"
        )

    def dropped(self, host: str, table: str) -> int:
        """Packets a fault's rules dropped so far (both sides of the link)."""
        total = 0
        for where in (host, self.base):
            listing = run(*self.exec_prefix(where), "nft", "list", "table", "inet", table)
            total += sum(int(n) for n in re.findall(r"counter packets (\d+)", listing))
        return total

    def heal(self, host: str, table: str) -> None:
        for where in (host, self.base):
            self.nft(where, f"delete table inet {table}")

    def redirect(self, host: str, to_port: int, port: int) -> None:
        """``host``'s connections to the base's ``port`` go to the base's ``to_port`` instead (a
        relay there): the client still believes it talks to the router's address."""
        rule = f"ip daddr {BASE_ADDRESS} tcp dport {port} dnat ip to {BASE_ADDRESS}:{to_port}"
        self.nft(host, _chain("relay", "nat", "output", -100, rule, family="ip"))


def _chain(table: str, kind: str, hook: str, priority: int, rule: str, family: str = "inet") -> str:
    return (
        f"table {family} {table} {{\n"
        f"  chain {hook} {{\n"
        f"    type {kind} hook {hook} priority {priority};\n"
        f"    {rule}\n"
        "  }\n"
        "}\n"
    )
