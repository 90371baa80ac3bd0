"""Multi-host as a supported mode: the broker and every agent in network namespaces of their own, joined by
veth pairs to a bridge in a namespace of this test (no address outside them, nothing in the host's own
namespace), the launcher in one more; the rows equal those of the same run on loopback."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import uuid

import pytest
from test_run import _strip_wall

pytestmark = pytest.mark.integration

SUBNET = "10.213.47"  # inside this test's namespaces only


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


def netns_usable() -> str | None:
    if os.geteuid() != 0:
        return "needs root (network namespaces and veth pairs)"
    if shutil.which("ip") is None:
        return "needs iproute2's ip"
    probe = f"vogs-probe-{uuid.uuid4().hex[:6]}"
    try:
        ip("netns", "add", probe)
    except subprocess.CalledProcessError as exc:
        return f"cannot create a network namespace here: {exc.stderr.strip()}"
    ip("netns", "del", probe)
    return None


class Hosts:
    """Namespaces named <tag>-<host>, each with one veth leg on a bridge in <tag>-sw."""

    def __init__(self, names: list[str]) -> None:
        self.tag = f"vg{uuid.uuid4().hex[:5]}"
        self.addresses: dict[str, str] = {}
        self.made: list[str] = []
        sw = self.ns("sw")
        self._add(sw)
        ip("-n", sw, "link", "add", "br0", "type", "bridge")
        ip("-n", sw, "link", "set", "br0", "up")
        for index, name in enumerate(names, start=1):
            ns = self.ns(name)
            self._add(ns)
            leg, peer = f"{self.tag}{index}a", f"{self.tag}{index}b"
            ip("link", "add", leg, "netns", sw, "type", "veth", "peer", "name", peer, "netns", ns)
            ip("-n", sw, "link", "set", leg, "master", "br0", "up")
            address = f"{SUBNET}.{index}"
            ip("-n", ns, "addr", "add", f"{address}/24", "dev", peer)
            ip("-n", ns, "link", "set", peer, "up")
            ip("-n", ns, "link", "set", "lo", "up")
            self.addresses[name] = address

    def ns(self, name: str) -> str:
        return f"{self.tag}-{name}"

    def _add(self, ns: str) -> None:
        ip("netns", "add", ns)
        self.made.append(ns)

    def remove(self) -> None:
        for ns in reversed(self.made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def test_broker_and_agents_on_separate_hosts_give_the_loopback_rows(runner, cache_home, tmp_path):
    why = netns_usable()
    if why:
        pytest.skip(why)
    args = ("--frames", "4", "--seed", "3", "--loss", "0.2", "--latency", "20")
    loopback = runner.run(*args, name="loopback")
    assert loopback.returncode == 0, loopback.log[-3000:]
    cavs = loopback.summary()["resolved"]["cavs"]
    hosts = Hosts(["launcher", "broker", *cavs])
    try:
        broker = hosts.addresses["broker"]
        prefixes = [f"--host-prefix=broker=ip netns exec {hosts.ns('broker')}"]
        prefixes += [f"--host-prefix={cav}=ip netns exec {hosts.ns(cav)}" for cav in cavs]
        out = tmp_path / "multihost"
        argv = ["ip", "netns", "exec", hosts.ns("launcher"), sys.executable, "-m", "vogs_cp", "run", "--out", str(out),
                "--quiet", "--rerun", "none", "--encoder", "oracle", "--fusion", "zero-shot",
                "--listen", f"tcp/{broker}:7447", *prefixes, *args]
        env = {**os.environ, "XDG_CACHE_HOME": str(cache_home), "OMP_NUM_THREADS": "1"}
        done = subprocess.run(argv, capture_output=True, text=True, timeout=300, env=env)
        assert done.returncode == 0, done.stderr[-3000:]
        run = json.loads((out / "run.json").read_text())
        assert run["zenoh_endpoint"] == f"tcp/{broker}:7447"
        rows = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
        assert _strip_wall(rows) == _strip_wall(loopback.rows())
        summary = json.loads((out / "summary.json").read_text())
        assert summary["complete"] and summary["packets_by_status"] == loopback.summary()["packets_by_status"]
    finally:
        hosts.remove()
