"""No one else drives, with real fleets: an attacker on the same domain and in the same namespace, and
two fleets side by side, each against a clean run of the same seed.

The rules these rely on (keys, MACs, gates, size bounds) are checked by hand in test_security_rules.py.
"""

from __future__ import annotations

import collections
import json
import subprocess
import threading

import pytest
import rosutil
from fleet_util import AVFLEET, make_policy, run_fleet

from fleet_contract import auth
from merge_scenario.metrics import METRIC_KEYS

# -- real fleets -----------------------------------------------------------------------------------
HORIZON = 300  # the attacker needs up to about 1.5 s (some 200 steps) to be matched by the fleet
FLEET = ("--scenario", "merge2", "--horizon", str(HORIZON), "--pool", "6", "--mode", "threads", "--seed", "11")


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    return make_policy(tmp_path_factory.mktemp("policy") / "strong_random")


# The flood, per real observation of a slot: forged commands for it, and replays of its older real
# observations (and per step of older real rosters). More than the writers' depth (topics.DEPTH) of
# each kind arrives per step on a topic: in a reader only that deep, real messages were evicted.
FORGED_PER_OBS = 24
REPLAYS = 6
# The attacker's own writers keep what they send until the fleet's readers acknowledged it.
ATTACKER_DEPTH = 1000


class Attacker(rosutil.Stranger):
    """A stranger on the fleet's domain and namespace who knows the contract but not the key: for
    every observation it sees it floods the slot with forged commands (none, or its own MAC) and
    oversized messages, replays the real commands it hears and older real observations and rosters,
    forges observations and rosters, and calls every load_policy service."""

    def __init__(self, namespace: str, pool: int, policy: str, last_step: int):
        import av_msgs.msg as m
        import av_msgs.srv

        from fleet_contract import topics

        super().__init__("intruder", namespace)
        self.m, self.policy, self.last_step = m, policy, last_step
        self.key = auth.FleetKeys(auth.new_key())
        self.sent = {"commands": 0, "replays": 0, "observations": 0, "rosters": 0, "calls": 0,
                     "observation_replays": 0, "roster_replays": 0}
        # Forged observations sent once the slot's controller was seen to have matched this writer
        # (``heard``): DDS drops what a volatile reader gets before it matches the writer itself.
        self.heard_observations = 0
        self.heard: set[int] = set()
        self.obs_sent = [0] * pool
        self.answers = []
        qos, deep = topics.reliable(), topics.reliable()
        deep.depth = ATTACKER_DEPTH
        self.cmd_pubs = [self.node.create_publisher(m.AccelCmd, topics.accel_cmd(s), deep) for s in range(pool)]
        self.obs_pubs = [self.node.create_publisher(m.Observation, topics.observation(s), qos) for s in range(pool)]
        self.roster_pub = self.node.create_publisher(m.FleetRoster, topics.ROSTER, qos)
        # Oversized forgeries (a 240 KB observation, a 20,000-entry roster, a 64 KB command), serialized
        # once, sent from the flood node's participant.
        from rclpy.serialization import serialize_message

        flood_node = self.flood_node

        self.huge = {"observation": serialize_message(m.Observation(features=[0.0] * 60_000, mac=b"x" * 32)),
                     "roster": serialize_message(m.FleetRoster(entries=[m.RosterEntry(vehicle_id=f"rl_highway.{i}")
                                                                        for i in range(20_000)])),
                     "command": serialize_message(m.AccelCmd(vehicle_id="v" * 65_536, mac=b"x" * 32))}
        self.oversized = {"observations": 0, "rosters": 0, "commands": 0}
        self.flood_pubs = {"observation": [flood_node.create_publisher(m.Observation, topics.observation(s), qos)
                                           for s in range(pool)],
                           "command": [flood_node.create_publisher(m.AccelCmd, topics.accel_cmd(s), qos)
                                       for s in range(pool)],
                           "roster": flood_node.create_publisher(m.FleetRoster, topics.ROSTER, qos)}
        # Replays of the real observations and rosters it heard, MAC and all, from older steps.
        self.replay_pubs = {"observation": [self.node.create_publisher(m.Observation, topics.observation(s), deep)
                                            for s in range(pool)],
                            "roster": self.node.create_publisher(m.FleetRoster, topics.ROSTER, deep)}
        self.real_obs = [collections.deque(maxlen=REPLAYS + 1) for _ in range(pool)]
        self.real_rosters = collections.deque(maxlen=REPLAYS + 1)
        self.seen: set[tuple] = set()  # (slot or "roster", episode, step) of the real messages heard
        # Raw, so that its own oversized messages cost it no deserialization.
        for s in range(pool):
            self.node.create_subscription(m.Observation, topics.observation(s), self._small(
                m.Observation, lambda o, s=s: self.on_obs(s, o)), qos, raw=True)
            self.node.create_subscription(m.AccelCmd, topics.accel_cmd(s), self._small(
                m.AccelCmd, lambda c, s=s: self.on_cmd(s, c)), qos, raw=True)
        self.node.create_subscription(m.FleetRoster, topics.ROSTER, self._small(m.FleetRoster, self.on_roster),
                                      qos, raw=True)
        self.clients = [self.node.create_client(av_msgs.srv.LoadPolicy, topics.LOAD_POLICY),
                        self.node.create_client(av_msgs.srv.LoadPolicy, topics.controller_load_policy(0))]
        self.replayed: set[tuple[int, int]] = set()
        self.rostered: set[int] = set()
        self.stop = threading.Event()

    def matched(self) -> bool:
        """Whether the fleet's readers have matched every one of its writers (what is sent before is lost);
        its own readers of the command and observation topics count too, so those need two."""
        pubs = (*self.cmd_pubs, *self.obs_pubs, *self.flood_pubs["observation"], *self.flood_pubs["command"],
                *self.replay_pubs["observation"])
        return (all(p.get_subscription_count() >= 2 for p in pubs)
                and all(p.get_subscription_count() >= 1
                        for p in (self.roster_pub, self.flood_pubs["roster"], self.replay_pubs["roster"])))

    @staticmethod
    def _small(msg_type, callback):
        from rclpy.serialization import deserialize_message

        return lambda raw: len(raw) < 4096 and callback(deserialize_message(raw, msg_type))

    def _first(self, key) -> bool:
        """Whether a message of ``key`` is heard for the first time: the real one, not its own copy."""
        new = key not in self.seen
        self.seen.add(key)
        return new

    def on_obs(self, slot, o):
        if (o.mac and bytes(o.mac) == b"forged!") or not self._first((slot, o.episode, o.step)):
            return  # its own forgery or replay
        self.real_obs[slot].append(o)
        if not self.matched() or o.step >= self.last_step:
            return  # too early to count on delivery; too late to be counted before the fleet stops
        m = self.m
        for k in range(FORGED_PER_OBS):
            c = m.AccelCmd(episode=o.episode, step=o.step, vehicle_id=o.vehicle_id, slot=slot, accel=-1.5,
                           policy_hash="intruder", neighbours_used=0, seq=2**62)
            if k % 2:  # well formed, MAC'd under a key of its own
                c.mac = auth.mac(self.key.slot(slot), auth.command_bytes(c))
            self.cmd_pubs[slot].publish(c)
            self.sent["commands"] += 1
        self.flood(slot)
        for old in list(self.real_obs[slot])[:-1]:
            self.replay_pubs["observation"][slot].publish(old)
            self.sent["observation_replays"] += 1
        fake = m.Observation(header=o.header, episode=o.episode, step=o.step, vehicle_id=o.vehicle_id, slot=slot,
                             position=o.position, speed=0.0, edge_id=o.edge_id, lane_index=o.lane_index,
                             features=[0.0] * len(o.features), feature_names=list(o.feature_names), mac=b"forged!")
        self._check_heard(slot)
        self.obs_pubs[slot].publish(fake)
        self.sent["observations"] += 1
        self.obs_sent[slot] += 1
        self.heard_observations += slot in self.heard
        roster = m.FleetRoster(header=type(o.header)(stamp=o.header.stamp, frame_id="intruder"), episode=o.episode,
                               step=o.step, entries=[])
        roster.mac = auth.mac(self.key.bridge, auth.roster_bytes(roster))
        if o.step not in self.rostered:  # one per step: a flood would overflow the reader's queue
            self.rostered.add(o.step)
            self.roster_pub.publish(roster)
            self.sent["rosters"] += 1

    def on_roster(self, r):
        if r.header.frame_id == "intruder" or not self._first(("roster", r.episode, r.step)):
            return  # its own forgery or replay
        self.real_rosters.append(r)
        if self.matched() and r.step < self.last_step:
            for old in list(self.real_rosters)[:-1]:
                self.replay_pubs["roster"].publish(old)
                self.sent["roster_replays"] += 1

    def flood(self, slot):
        self.flood_pubs["observation"][slot].publish(self.huge["observation"])
        self.oversized["observations"] += 1
        self.flood_pubs["command"][slot].publish(self.huge["command"])
        self.oversized["commands"] += 1
        if slot == 0:  # about once per step: the roster's reader is off while no slot is bound
            self.flood_pubs["roster"].publish(self.huge["roster"])
            self.oversized["rosters"] += 1

    def _check_heard(self, slot):
        """A reliable reader acknowledges only writers it has matched: once every reader acknowledged
        the forgeries sent so far, every later one reaches them."""
        from rclpy.duration import Duration

        if slot not in self.heard and self.obs_sent[slot] and self.obs_pubs[slot].wait_for_all_acked(Duration()):
            self.heard.add(slot)

    def on_cmd(self, slot, c):
        if (c.policy_hash == "intruder" or (slot, c.seq) in self.replayed or not self.matched()
                or c.step >= self.last_step):
            return
        self.replayed.add((slot, c.seq))
        self.cmd_pubs[slot].publish(c)  # a copy of the real command, MAC and all
        self.sent["replays"] += 1

    def call_services(self):
        from av_msgs.srv import LoadPolicy

        for client in self.clients:
            if client.service_is_ready():
                for req in (LoadPolicy.Request(path=self.policy),
                            auth.sign_request(self.key, client.service_name, LoadPolicy.Request(path=self.policy),
                                              "intruder", 2**63)):
                    self.answers.append(client.call_async(req))
                    self.sent["calls"] += 1

    def run(self, until):
        called_at = 0
        while not until():
            self.executor.spin_once(timeout_sec=0.02)
            if self.sent["observations"] >= 20 + called_at * 40 and called_at < 3:
                self.call_services()
                called_at += 1


@pytest.mark.ros
def test_an_attacker_on_the_domain_changes_nothing_and_every_forgery_is_counted(ros_env, tmp_path, policy_dir):
    clean = run_fleet(ros_env, tmp_path / "clean", *FLEET, "--policy", str(policy_dir))
    ns = "/fleet_under_attack"
    # In place before the fleet starts, so it has matched the fleet by the time the first AV enters.
    attacker = Attacker(ns, 6, str(policy_dir), last_step=HORIZON - 20)
    proc = subprocess.Popen([str(AVFLEET), "run", "--out", str(tmp_path / "attacked"), *FLEET,
                             "--policy", str(policy_dir), "--namespace", ns], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        attacker.run(until=lambda: proc.poll() is not None)
        out = proc.communicate(timeout=60)[0].decode()
        answers = [f.result() for f in attacker.answers if f.done()]
    finally:
        attacker.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out[-3000:]
    res = json.loads((tmp_path / "attacked" / "results.json").read_text())
    (ep,), (ref,) = res["episodes"], clean["episodes"]
    # No real message was evicted by the flood: every command applied, every neighbour heard in time.
    assert ep["commands_missing"] == 0 and ep["commands_applied"] == ref["commands_applied"], res["commands_rejected"]
    assert res["gather_timeouts"] == 0
    for key in METRIC_KEYS:
        assert ep[key] == ref[key], key
    assert res["namespace"] == ns and clean["namespace"].startswith("/fleet_")
    assert all(p["policy_hash"] == clean["policy_hash"] for p in ep["policies"])
    sent = attacker.sent
    assert min(sent.values()) > 0, sent
    # every forgery is counted, none evicted (the attacker stops 20 steps before the end, so none is
    # still in flight)
    rejected = res["commands_rejected"]
    assert rejected["unauthenticated"] + rejected["forged"] == sent["commands"]
    assert rejected["unauthenticated"] > 0 and rejected["forged"] > 0
    assert rejected["replayed"] == sent["replays"]
    # Oversized forgeries: refused before any MAC. Not all need arrive: large samples outlive the
    # attacker's own 20-deep writer history before they are acked.
    assert 0 < rejected["oversized"] <= attacker.oversized["commands"]
    dropped = res["messages_dropped"]
    # Each forged observation reaches its slot's controller (threads mode: one process, whose
    # listening node hears no observation topic): counted once, if sent after the controller matched
    # the attacker's writer. One sent before may be lost (a volatile reader drops what a writer sends
    # before the reader has matched it), so it may or may not be counted.
    assert attacker.heard_observations <= dropped["observation_forged"] <= sent["observations"]
    assert dropped["roster_forged"] == sent["rosters"]  # one process, one listening node
    oversized = attacker.oversized
    assert 0 < dropped["observation_oversized"] <= oversized["observations"]
    assert 0 < dropped["roster_oversized"] <= oversized["rosters"]
    assert answers and not any(a.success for a in answers)
    assert all("refused" in a.message for a in answers)
    assert res["load_policy_refused"]["total"] + dropped.get("load_policy_unauthenticated", 0) \
        + dropped.get("load_policy_forged", 0) == len(answers)
    # thousands of forgeries, a few lines: per sender and reason, the first and then at most one every
    # 5 s of the run (a bound that holds however long the run takes on this machine)
    import re
    from collections import Counter

    bridge_log = (tmp_path / "attacked" / "bridge.log").read_text()
    kinds = Counter(re.findall(r"\[WARN\].*?\]: (.+?): (?:rejected a message|\d+ more rejected) \((\w+)\)", bridge_log))
    assert kinds and max(kinds.values()) <= 2 + res["wall_s"] / auth.RejectionLog().every_s, kinds
    assert bridge_log.count("[WARN]") < sum(sent.values()) / 50


@pytest.mark.ros
def test_two_fleets_on_one_domain_each_give_their_solo_metrics(ros_env, tmp_path, policy_dir):
    solo = run_fleet(ros_env, tmp_path / "solo", *FLEET, "--policy", str(policy_dir))
    procs = [subprocess.Popen([str(AVFLEET), "run", "--out", str(tmp_path / f"side{k}"), *FLEET,
                               "--policy", str(policy_dir)], env=ros_env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, stdin=subprocess.DEVNULL) for k in (0, 1)]
    for p in procs:
        err = p.communicate(timeout=300)[1].decode()
        assert p.returncode == 0, err[-3000:]
    results = [json.loads((tmp_path / f"side{k}" / "results.json").read_text()) for k in (0, 1)]
    assert results[0]["namespace"] != results[1]["namespace"]
    for res in results:
        (ep,), (ref,) = res["episodes"], solo["episodes"]
        for key in METRIC_KEYS:
            assert ep[key] == ref[key], key
        assert res["commands_rejected"]["total"] == 0 and res["messages_dropped"]["total"] == 0
        assert ep["commands_applied"] == ref["commands_applied"]
