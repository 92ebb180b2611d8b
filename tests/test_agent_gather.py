"""One controller process against a hand-driven bridge: it waits for the neighbours the roster
lists, but only up to its gather timeout, then acts on what it heard and says what was missing."""

from __future__ import annotations

import signal
import time

import pytest
from fleet_util import make_policy
from rosutil import ros_node, signed, spin_until

pytestmark = pytest.mark.ros

GATHER_S = 0.4


def test_agent_acts_after_the_gather_timeout_without_a_lost_neighbour(spawn, tmp_path, fleet_key):
    import av_msgs.msg

    from fleet_contract import topics
    from merge_scenario import FEATURE_NAMES

    policy = make_policy(tmp_path / "policy")
    agent = spawn("avfleet.cli", "agent", "--slot", "0", "--pool", "2", "--policy", str(policy),
                  "--gather-timeout", str(GATHER_S), "--key-file", fleet_key.path, name="agent")
    m = av_msgs.msg
    with ros_node("fake_bridge") as (node, executor):
        qos = topics.reliable()
        roster = node.create_publisher(m.FleetRoster, topics.ROSTER, qos)
        obs = [node.create_publisher(m.Observation, topics.observation(s), qos) for s in range(2)]
        cmds = []
        node.create_subscription(m.AccelCmd, topics.accel_cmd(0), lambda c: cmds.append((time.monotonic(), c)), qos)
        spin_until(executor, lambda: all(p.get_subscription_count() >= 1 for p in [roster, *obs])
                   and node.count_publishers(topics.accel_cmd(0)) >= 1, 60, f"the agent ({agent.log_path})")

        def observation(slot, step, position):
            return signed(fleet_key.keys, m.Observation(
                episode=0, step=step, vehicle_id=f"rl_{slot}", slot=slot, position=position, speed=10.0,
                edge_id="inflow_highway", lane_index=0, features=[0.5] * len(FEATURE_NAMES),
                feature_names=list(FEATURE_NAMES)))

        def publish_step(step, slots):
            roster.publish(signed(fleet_key.keys, m.FleetRoster(episode=0, step=step, entries=[
                m.RosterEntry(slot=s, vehicle_id=f"rl_{s}") for s in (0, 1)])))
            for s in slots:
                obs[s].publish(observation(s, step, 300.0 - 20 * s))
            sent = time.monotonic()
            spin_until(executor, lambda: len(cmds) > step, 10, f"the command for step {step}")
            return cmds[step][0] - sent, cmds[step][1]

        # step 0: slot 1's observation is lost on the way
        waited, cmd = publish_step(0, slots=[0])
        assert waited >= GATHER_S * 0.9
        assert (cmd.step, cmd.neighbours_used) == (0, 0)
        # step 1: everyone is heard, so no waiting for the timeout
        waited, cmd = publish_step(1, slots=[0, 1])
        assert waited < GATHER_S
        assert (cmd.step, cmd.neighbours_used) == (1, 1)
    log = agent.log_path.read_text()
    assert "episode 0 step 0: acting after the 0.4 s gather timeout without slots [1]" in log
    assert "step 1: acting after" not in log


def test_agent_skips_and_counts_malformed_observations_and_unknown_slots(spawn, tmp_path, fleet_key):
    import json
    import math

    import av_msgs.msg

    from fleet_contract import topics
    from merge_scenario import FEATURE_NAMES

    policy = make_policy(tmp_path / "policy")
    stats = tmp_path / "stats.json"
    agent = spawn("avfleet.cli", "agent", "--slot", "0", "--pool", "2", "--policy", str(policy),
                  "--gather-timeout", str(GATHER_S), "--key-file", fleet_key.path, "--stats", str(stats), name="agent")
    m = av_msgs.msg
    names = list(FEATURE_NAMES)
    with ros_node("fake_bridge") as (node, executor):
        qos = topics.reliable()
        roster = node.create_publisher(m.FleetRoster, topics.ROSTER, qos)
        obs = [node.create_publisher(m.Observation, topics.observation(s), qos) for s in range(2)]
        cmds = []
        node.create_subscription(m.AccelCmd, topics.accel_cmd(0), cmds.append, qos)
        spin_until(executor, lambda: all(p.get_subscription_count() >= 1 for p in [roster, *obs])
                   and node.count_publishers(topics.accel_cmd(0)) >= 1, 60, f"the agent ({agent.log_path})")

        def observation(slot, step, **bad):
            fields = dict(episode=0, step=step, vehicle_id=f"rl_{slot}", slot=slot, position=300.0 - 20 * slot,
                          speed=10.0, edge_id="inflow_highway", lane_index=0, features=[0.5] * len(names),
                          feature_names=names) | bad
            return signed(fleet_key.keys, m.Observation(**fields))

        # step 0: the neighbour's observation is malformed three ways, the roster names slot 7 too
        roster.publish(signed(fleet_key.keys, m.FleetRoster(episode=0, step=0, entries=[
            m.RosterEntry(slot=s, vehicle_id=f"rl_{s}") for s in (0, 1, 7)])))
        obs[1].publish(observation(1, 0, features=[0.5] * 3))
        obs[1].publish(observation(1, 0, features=[math.nan] + [0.5] * (len(names) - 1)))
        obs[1].publish(observation(1, 0, feature_names=names[::-1]))
        obs[0].publish(observation(0, 0, position=math.inf))  # its own, unusable
        obs[0].publish(observation(0, 0))
        spin_until(executor, lambda: len(cmds) >= 1, 10, "the command for step 0")
        assert cmds[0].step == 0 and cmds[0].neighbours_used == 0 and math.isfinite(cmds[0].accel)
    agent.send_signal(signal.SIGINT)
    assert agent.wait(timeout=30) == 0
    dropped = json.loads(stats.read_text())["0"]["dropped"]
    assert dropped == {"observation_nonfinite": 2, "observation_wrong_features": 2, "roster_unknown_slot": 1}


def test_a_process_hears_its_neighbours_once_for_all_its_controllers(spawn, tmp_path, fleet_key):
    import json

    import av_msgs.msg

    from fleet_contract import topics
    from merge_scenario import FEATURE_NAMES

    policy = make_policy(tmp_path / "policy")
    stats = tmp_path / "stats.json"
    # slots 0-2 in one process, slot 3 (its neighbour) left to the test
    agent = spawn("avfleet.cli", "agent", "--slot", "0-2", "--pool", "4", "--policy", str(policy),
                  "--gather-timeout", str(GATHER_S), "--key-file", fleet_key.path, "--stats", str(stats), name="agent")
    m = av_msgs.msg
    with ros_node("fake_bridge") as (node, executor):
        qos = topics.reliable()
        roster = node.create_publisher(m.FleetRoster, topics.ROSTER, qos)
        obs = [node.create_publisher(m.Observation, topics.observation(s), qos) for s in range(4)]
        cmds = []
        for s in range(3):
            node.create_subscription(m.AccelCmd, topics.accel_cmd(s), cmds.append, qos)
        spin_until(executor, lambda: roster.get_subscription_count() >= 1 and all(
            node.count_publishers(topics.accel_cmd(s)) >= 1 for s in range(3)), 60, f"the agent ({agent.log_path})")
        # one listening node for the process, named for its slots; it reads only the other slots' topics
        def readers():
            return [{i.node_name for i in node.get_subscriptions_info_by_topic(f"/{t}")}
                    for t in [topics.ROSTER, *(topics.observation(s) for s in range(4))]]

        expected = [{"_av_controller_0to2_listen"}, {"av_controller_0"}, {"av_controller_1"}, {"av_controller_2"},
                    {"_av_controller_0to2_listen"}]
        try:
            spin_until(executor, lambda: readers() == expected, 20, "the readers' names")
        except AssertionError:
            assert readers() == expected

        def observation(slot, step):
            return signed(fleet_key.keys, m.Observation(
                episode=0, step=step, vehicle_id=f"rl_{slot}", slot=slot, position=400.0 - 30 * slot, speed=10.0,
                edge_id="inflow_highway", lane_index=0, features=[0.5] * len(FEATURE_NAMES),
                feature_names=list(FEATURE_NAMES)))

        for step in range(3):
            roster.publish(signed(fleet_key.keys, m.FleetRoster(episode=0, step=step, entries=[
                m.RosterEntry(slot=s, vehicle_id=f"rl_{s}") for s in range(4)])))
            for s in (3, 2, 1, 0):
                obs[s].publish(observation(s, step))
            spin_until(executor, lambda n=3 * (step + 1): len(cmds) >= n, 10, f"the commands of step {step}")
        # each controller heard the other three: two from its own process, one through the listener
        assert sorted((c.step, c.slot, c.neighbours_used) for c in cmds) == [
            (step, s, 3) for step in range(3) for s in range(3)]
        # a forgery on slot 3's topic reaches the process once, not once per controller
        forged = observation(3, 3)
        forged.mac = bytes(32)
        obs[3].publish(forged)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
    agent.send_signal(signal.SIGINT)
    assert agent.wait(timeout=30) == 0
    dropped = {slot: s["dropped"] for slot, s in json.loads(stats.read_text()).items()}
    assert dropped == {"0": {"observation_forged": 1}, "1": {}, "2": {}}
