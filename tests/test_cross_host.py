"""The fleet across hosts: a bridge and two controller hosts in network namespaces of their own,
joined by veth links to a switch, with private addresses that exist only inside them. Lockstep
without loss must give exactly what the in-process fleet gives, every socket of every part must be
bound to its host's private address, and the fleet's traffic must cross the links."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path

import pytest
from fleet_util import inprocess_episode, make_policy

from fleet_contract import rosenv
from fleet_launch import processes
from merge_scenario.metrics import METRIC_KEYS

pytestmark = pytest.mark.ros

SUBNET = "10.231.{}.{}"  # inside the test's namespaces only
HOSTS = ("bridge", "agents_a", "agents_b")


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


def _netns_unavailable() -> str | None:
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"avf-probe-{uuid.uuid4().hex[:6]}"
    r = _ip("netns", "add", probe)
    if r.returncode:
        return f"cannot create a network namespace: {r.stderr.strip()}"
    _ip("netns", "del", probe)
    return None


class PrivateNetwork:
    """Namespaces ``<tag>-<host>`` with ``eth0`` at 10.231.N.(i+1)/24, all on a bridge in ``<tag>-switch``."""

    def __init__(self):
        self.tag = f"avf{uuid.uuid4().hex[:6]}"
        self.subnet = os.getpid() % 200 + 20
        self.names = {h: f"{self.tag}-{h}" for h in HOSTS}
        self.switch = f"{self.tag}-switch"
        self.address = {h: SUBNET.format(self.subnet, i + 1) for i, h in enumerate(HOSTS)}
        self.created: list[str] = []

    def _must(self, *args: str) -> None:
        r = _ip(*args)
        assert r.returncode == 0, f"ip {' '.join(args)}: {r.stderr}"

    def up(self) -> None:
        for ns in (self.switch, *self.names.values()):
            self._must("netns", "add", ns)
            self.created.append(ns)
            self._must("-n", ns, "link", "set", "lo", "up")
        self._must("-n", self.switch, "link", "add", "br0", "type", "bridge")
        self._must("-n", self.switch, "link", "set", "br0", "up")
        for i, host in enumerate(HOSTS):
            ns, port = self.names[host], f"p{i}"
            self._must("-n", self.switch, "link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", ns)
            self._must("-n", self.switch, "link", "set", port, "master", "br0")
            self._must("-n", self.switch, "link", "set", port, "up")
            self._must("-n", ns, "addr", "add", f"{self.address[host]}/24", "dev", "eth0")
            self._must("-n", ns, "link", "set", "eth0", "up")

    def down(self) -> None:
        for ns in reversed(self.created):  # deleting a namespace removes its links too
            _ip("netns", "del", ns)
        for profile in Path(tempfile.gettempdir()).glob("avfleet-dds-private-*.xml"):
            if SUBNET.format(self.subnet, "") in profile.read_text():  # the profiles of this test's addresses
                profile.unlink()

    def bytes_sent(self, host: str) -> int:
        stats = json.loads(_ip("-n", self.names[host], "-j", "-s", "link", "show", "eth0").stdout)
        return stats[0]["stats64"]["tx"]["bytes"]


@pytest.fixture
def network():
    reason = _netns_unavailable()
    if reason:
        print(f"skipped: {reason}")
        pytest.skip(reason)
    net = PrivateNetwork()
    try:
        net.up()
        yield net
    finally:
        net.down()
        assert not set(net.created) & set(_ip("netns", "list").stdout.split()), "namespaces left behind"


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    return make_policy(tmp_path_factory.mktemp("policy") / "strong_random")


def test_a_fleet_across_three_hosts_matches_the_inprocess_fleet(ros_env, network, tmp_path, policy_dir, fleet_key):
    peers = ",".join(network.address[h] for h in HOSTS)
    common = ["--pool", "4", "--key-file", fleet_key.path, "--peers", peers, "--namespace", "crosshost"]
    parts = {
        "bridge": ["bridge", "--scenario", "merge2", "--horizon", "60", "--seed", "5",
                   "--out", str(tmp_path / "bridge"), "--ready-timeout", "90"],
        "agents_a": ["agent", "--slot", "0-1", "--policy", str(policy_dir)],
        "agents_b": ["agent", "--slot", "2-3", "--policy", str(policy_dir)],
    }
    procs, logs = {}, {}
    try:
        for host in ("agents_a", "agents_b", "bridge"):
            logs[host] = tmp_path / f"{host}.log"
            procs[host] = subprocess.Popen(
                ["ip", "netns", "exec", network.names[host], sys.executable, "-m", "avfleet.cli",
                 *parts[host], *common],
                env=ros_env, stdout=open(logs[host], "w"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                start_new_session=True)  # `ip netns exec` execs the command: the PID is the part's
        sockets = {}
        assert procs["bridge"].wait(timeout=200) == 0, logs["bridge"].read_text()[-3000:]
        for host in ("agents_a", "agents_b"):
            sockets[host] = {rosenv.dotted(a) for a, _ in rosenv.udp_sockets(procs[host].pid)}
    finally:
        for p in procs.values():
            processes.stop(p)
    # every socket of a controller host is on its private address: no loopback, no wildcard
    for host, addrs in sockets.items():
        assert addrs == {network.address[host]}, (host, addrs)
    # the bridge host sent the observations over its link, and each controller host its commands
    assert network.bytes_sent("bridge") > 200_000
    assert min(network.bytes_sent("agents_a"), network.bytes_sent("agents_b")) > 20_000
    res = json.loads((tmp_path / "bridge" / "bridge.json").read_text())
    (ep,) = res["episodes"]
    ref = inprocess_episode(policy_dir, "merge2", 60, 5, 4)
    for key in METRIC_KEYS:
        assert ep[key] == ref[key], key
    assert ep["commands_applied"] == ref["commands_applied"] > 0
    assert ep["commands_missing"] == 0
