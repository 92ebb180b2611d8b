"""One controller process against a hand-driven bridge: it waits for the neighbours the roster
lists, but only up to its gather timeout, then acts on what it heard and says what was missing."""

from __future__ import annotations

import contextlib
import json
import math
import signal
import time

import pytest
from fleet_util import make_policy
from rosutil import ros_node, signed, spin_until

pytestmark = pytest.mark.ros

GATHER_S = 0.4


class HandBridge:
    """The bridge's side of the contract on a test node: the roster and every slot's observation
    topic to publish on (signed with the fleet's key), and the commands of the agent's slots."""

    def __init__(self, node, executor, keys, pool: int, agent_slots: range):
        import av_msgs.msg

        from fleet_contract import topics
        from merge_scenario import FEATURE_NAMES

        self.m, self.node, self.executor, self.keys = av_msgs.msg, node, executor, keys
        self.names = list(FEATURE_NAMES)
        qos = topics.reliable()
        self.roster_pub = node.create_publisher(self.m.FleetRoster, topics.ROSTER, qos)
        self.obs = [node.create_publisher(self.m.Observation, topics.observation(s), qos) for s in range(pool)]
        self.cmds: list[tuple[float, object]] = []  # (monotonic time heard, AccelCmd)
        for s in agent_slots:
            node.create_subscription(self.m.AccelCmd, topics.accel_cmd(s),
                                     lambda c: self.cmds.append((time.monotonic(), c)), qos)
        self.agent_slots = agent_slots

    def wait_for(self, agent, observed: range) -> None:
        """Until the agent reads the roster and the ``observed`` slots' topics and publishes its commands."""
        from fleet_contract import topics

        spin_until(self.executor, lambda: self.roster_pub.get_subscription_count() >= 1
                   and all(self.obs[s].get_subscription_count() >= 1 for s in observed)
                   and all(self.node.count_publishers(topics.accel_cmd(s)) >= 1 for s in self.agent_slots),
                   60, f"the agent ({agent.log_path})")

    def observation(self, slot: int, step: int, **fields):
        """Slot's observation at ``step`` (vehicles 20 m apart), with ``fields`` replaced."""
        return signed(self.keys, self.m.Observation(**(dict(
            episode=0, step=step, vehicle_id=f"rl_{slot}", slot=slot, position=300.0 - 20 * slot, speed=10.0,
            edge_id="inflow_highway", lane_index=0, features=[0.5] * len(self.names),
            feature_names=self.names) | fields)))

    def roster(self, step: int, slots) -> None:
        self.roster_pub.publish(signed(self.keys, self.m.FleetRoster(episode=0, step=step, entries=[
            self.m.RosterEntry(slot=s, vehicle_id=f"rl_{s}") for s in slots])))

    def until_commands(self, n: int, what: str) -> None:
        spin_until(self.executor, lambda: len(self.cmds) >= n, 10, what)


@contextlib.contextmanager
def hand_bridge(fleet_key, pool: int, agent_slots: range):
    with ros_node("fake_bridge") as (node, executor):
        yield HandBridge(node, executor, fleet_key.keys, pool, agent_slots)


def test_agent_acts_after_the_gather_timeout_without_a_lost_neighbour(spawn, tmp_path, fleet_key):
    policy = make_policy(tmp_path / "policy")
    stats = tmp_path / "stats.json"
    agent = spawn("avfleet.cli", "agent", "--slot", "0", "--pool", "2", "--policy", str(policy),
                  "--gather-timeout", str(GATHER_S), "--key-file", fleet_key.path, "--stats", str(stats), name="agent")
    with hand_bridge(fleet_key, 2, range(1)) as bridge:
        bridge.wait_for(agent, observed=range(2))

        def publish_step(step, slots):
            bridge.roster(step, (0, 1))
            for s in slots:
                bridge.obs[s].publish(bridge.observation(s, step))
            sent = time.monotonic()
            bridge.until_commands(step + 1, f"the command for step {step}")
            heard, cmd = bridge.cmds[step]
            return heard - sent, cmd

        # step 0: slot 1's observation is lost on the way
        waited, cmd = publish_step(0, slots=[0])
        assert waited >= GATHER_S * 0.9
        assert (cmd.step, cmd.neighbours_used) == (0, 0)
        # step 1: everyone is heard, so no waiting for the timeout (the log below says so: a wall-clock
        # bound would fail on a busy machine)
        _, cmd = publish_step(1, slots=[0, 1])
        assert (cmd.step, cmd.neighbours_used) == (1, 1)
    log = agent.log_path.read_text()
    assert "episode 0 step 0: acting after the 0.4 s gather timeout without slots [1]" in log
    assert "step 1: acting after" not in log
    agent.send_signal(signal.SIGINT)
    assert agent.wait(timeout=30) == 0
    assert json.loads(stats.read_text())["0"]["gather_timeouts"] == 1  # counted, for `avfleet run`'s result


def test_agent_skips_and_counts_malformed_observations_and_unknown_slots(spawn, tmp_path, fleet_key):
    policy = make_policy(tmp_path / "policy")
    stats = tmp_path / "stats.json"
    # a pool of 3: a roster of three entries is within the size bound, so its slot 7 reaches the slot check
    agent = spawn("avfleet.cli", "agent", "--slot", "0", "--pool", "3", "--policy", str(policy),
                  "--gather-timeout", str(GATHER_S), "--key-file", fleet_key.path, "--stats", str(stats), name="agent")
    with hand_bridge(fleet_key, 3, range(1)) as bridge:
        bridge.wait_for(agent, observed=range(3))
        n = len(bridge.names)
        # step 0: the neighbour's observation is malformed three ways, the roster names slot 7 too
        bridge.roster(0, (0, 1, 7))
        bridge.obs[1].publish(bridge.observation(1, 0, features=[0.5] * 3))
        bridge.obs[1].publish(bridge.observation(1, 0, features=[math.nan] + [0.5] * (n - 1)))
        bridge.obs[1].publish(bridge.observation(1, 0, feature_names=bridge.names[::-1]))
        bridge.obs[0].publish(bridge.observation(0, 0, position=math.inf))  # its own, unusable
        bridge.obs[0].publish(bridge.observation(0, 0))
        bridge.until_commands(1, "the command for step 0")
        cmd = bridge.cmds[0][1]
        assert cmd.step == 0 and cmd.neighbours_used == 0 and math.isfinite(cmd.accel)
    agent.send_signal(signal.SIGINT)
    assert agent.wait(timeout=30) == 0
    dropped = json.loads(stats.read_text())["0"]["dropped"]
    assert dropped == {"observation_nonfinite": 2, "observation_wrong_features": 2, "roster_unknown_slot": 1}


def test_a_process_hears_its_neighbours_once_for_all_its_controllers(spawn, tmp_path, fleet_key):
    from fleet_contract import topics

    policy = make_policy(tmp_path / "policy")
    stats = tmp_path / "stats.json"
    # slots 0-2 in one process, slot 3 (its neighbour) left to the test
    agent = spawn("avfleet.cli", "agent", "--slot", "0-2", "--pool", "4", "--policy", str(policy),
                  "--gather-timeout", str(GATHER_S), "--key-file", fleet_key.path, "--stats", str(stats), name="agent")
    with hand_bridge(fleet_key, 4, range(3)) as bridge:
        bridge.wait_for(agent, observed=range(0))
        # one listening node for the process, named for its slots; it reads only the other slots' topics
        def readers():
            return [{i.node_name for i in bridge.node.get_subscriptions_info_by_topic(f"/{t}")}
                    for t in [topics.ROSTER, *(topics.observation(s) for s in range(4))]]

        expected = [{"_av_controller_0to2_listen"}, {"av_controller_0"}, {"av_controller_1"}, {"av_controller_2"},
                    {"_av_controller_0to2_listen"}]
        try:
            spin_until(bridge.executor, lambda: readers() == expected, 20, "the readers' names")
        except AssertionError:
            assert readers() == expected

        for step in range(3):
            bridge.roster(step, range(4))
            for s in (3, 2, 1, 0):
                bridge.obs[s].publish(bridge.observation(s, step))
            bridge.until_commands(3 * (step + 1), f"the commands of step {step}")
        # each controller heard the other three: two from its own process, one through the listener
        assert sorted((c.step, c.slot, c.neighbours_used) for _, c in bridge.cmds) == [
            (step, s, 3) for step in range(3) for s in range(3)]
        # a forgery on slot 3's topic reaches the process once, not once per controller
        forged = bridge.observation(3, 3)
        forged.mac = bytes(32)
        bridge.obs[3].publish(forged)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            bridge.executor.spin_once(timeout_sec=0.05)
    agent.send_signal(signal.SIGINT)
    assert agent.wait(timeout=30) == 0
    dropped = {slot: s["dropped"] for slot, s in json.loads(stats.read_text()).items()}
    assert dropped == {"0": {"observation_forged": 1}, "1": {}, "2": {}}
