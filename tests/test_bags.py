"""Recording a fleet into a rosbag2 bag, read back with the rosbags library itself, and its
episodes re-simulated from the recorded commands."""

from __future__ import annotations

import json
from collections import Counter

import pytest
from fleet_util import avfleet, make_policy, run_fleet

pytestmark = pytest.mark.ros

HORIZON = 60


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    import os

    from conftest import _reserve_domain

    from fleet_contract import rosenv

    d = tmp_path_factory.mktemp("bag")
    policy = make_policy(d / "policy")
    domain, lock = _reserve_domain()
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_LOG_DIR=str(d / "ros_log"))
    try:
        res = run_fleet(env, d / "run", "--scenario", "merge2", "--horizon", str(HORIZON), "--pool", "6",
                        "--mode", "threads", "--seed", "3", "--policy", str(policy), "--record", str(d / "bag"))
    finally:
        rosenv.clean_shm()
        lock.close()
    return d, res


def test_the_bag_holds_every_topic_as_the_library_reads_it(recorded):
    from rosbags.rosbag2 import Reader

    d, res = recorded
    ns = res["namespace"]
    assert (d / "bag" / "metadata.yaml").exists() and list((d / "bag").glob("*.mcap"))
    with Reader(d / "bag") as reader:
        counts = Counter({c.topic: c.msgcount for c in reader.connections})
        types = {c.topic: c.msgtype for c in reader.connections}
    assert types[f"{ns}/fleet/roster"] == "av_msgs/msg/FleetRoster" and types["/clock"] == "rosgraph_msgs/msg/Clock"
    assert counts[f"{ns}/fleet/roster"] == HORIZON and counts["/clock"] == HORIZON
    (ep,) = res["episodes"]
    cmds = sum(n for t, n in counts.items() if t.endswith("/accel_cmd"))
    obs = sum(n for t, n in counts.items() if t.endswith("/observation"))
    # lockstep without loss: one observation per bound slot and step, each answered once
    assert cmds == obs == ep["commands_applied"] > 0
    assert res["record"] == {"path": str(d / "bag"), "messages": sum(counts.values())}


def test_bag_info_and_metrics_reproduce_the_run(recorded):
    d, res = recorded
    info = avfleet({}, "bag", "info", str(d / "bag"), "--json", str(d / "info.json"))
    assert info.returncode == 0, info.stderr
    facts = json.loads((d / "info.json").read_text())
    assert facts["episodes"] == [0] and list(facts["policies"]) == [res["policy_hash"]]
    assert facts["run"]["episodes"] == [{"episode": 0, "seed": 3}] and "fleet/roster" in info.stdout
    m = avfleet({}, "bag", "metrics", str(d / "bag"), "--results", str(d / "run" / "results.json"),
                "--json", str(d / "metrics.json"))
    assert m.returncode == 0, m.stdout + m.stderr
    out = json.loads((d / "metrics.json").read_text())
    assert out["equal"] and "reproduce the run's metrics exactly" in m.stdout
    assert out["episodes"][0]["commands_applied"] == res["episodes"][0]["commands_applied"]


def test_bad_bags_and_record_paths_are_refused(recorded, tmp_path):
    d, _ = recorded
    r = avfleet({}, "bag", "info", str(tmp_path))
    assert r.returncode == 2 and "not a rosbag2 bag" in r.stderr
    r = avfleet({}, "run", "--record", str(d / "bag"), "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "exists; a bag is never overwritten" in r.stderr


def test_a_controller_fed_by_a_replayed_bag_sends_the_commands_it_recorded(spawn, ros_env, tmp_path, fleet_key):
    from rosutil import ros_node, spin_until

    from fleet_bags import read_messages

    policy = make_policy(tmp_path / "policy")
    ns = "/replayed"
    res = run_fleet(ros_env, tmp_path / "run", "--scenario", "merge2", "--horizon", "40", "--pool", "4",
                    "--mode", "threads", "--seed", "8", "--policy", str(policy), "--key-file", fleet_key.path,
                    "--namespace", ns, "--record", str(tmp_path / "bag"))
    slot = 1
    recorded = [(m.episode, m.step, m.vehicle_id, m.accel)
                for _, _, m in read_messages(tmp_path / "bag", {f"{ns}/av/slot_{slot}/accel_cmd"})]
    assert len(recorded) > 5 and res["commands_missing"] == 0
    spawn("avfleet.cli", "agent", "--slot", str(slot), "--pool", "4", "--policy", str(policy),
                  "--key-file", fleet_key.path, "--namespace", ns, name="agent")
    import av_msgs.msg

    from fleet_contract import topics

    got = []
    with ros_node("listener") as (node, executor):
        node.create_subscription(av_msgs.msg.AccelCmd, f"{ns}/{topics.accel_cmd(slot)}",
                                 lambda m: got.append((m.episode, m.step, m.vehicle_id, m.accel)), topics.reliable())
        spin_until(executor, lambda: node.count_publishers(f"{ns}/{topics.accel_cmd(slot)}") >= 1, 60, "the agent")
        replay = spawn("avfleet.cli", "replay", str(tmp_path / "bag"), "--rate", "2", name="replay")
        spin_until(executor, lambda: replay.poll() is not None, 120, f"the replay ({replay.log_path})")
        spin_until(executor, lambda: len(got) >= len(recorded), 10, "the last commands")
    assert replay.returncode == 0, replay.log_path.read_text()[-2000:]
    assert got == recorded
