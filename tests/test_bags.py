"""Recording a fleet into a rosbag2 bag, read back with the rosbags library itself, and its
episodes re-simulated from the recorded commands; the fleet's own sim clock, as the bag and a
user's node on sim time see it."""

from __future__ import annotations

import json
from collections import Counter

import pytest
from fleet_util import AVFLEET, avfleet, make_policy, run_fleet

pytestmark = pytest.mark.ros

# A lockstep deadline no machine, however loaded, runs past: a command that came late would be in
# the bag but not applied in the run, and the bag's re-simulation would differ from the run.
DEADLINE = ["--deadline", "30"]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A full-length episode (merge2's 750 steps) in processes mode, recorded."""
    import os

    from conftest import _reserve_domain

    from fleet_contract import rosenv

    d = tmp_path_factory.mktemp("bag")
    policy = make_policy(d / "policy")
    domain, lock = _reserve_domain()
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_LOG_DIR=str(d / "ros_log"))
    try:
        res = run_fleet(env, d / "run", "--scenario", "merge2", "--pool", "6", "--mode", "processes", "--seed", "3",
                        "--policy", str(policy), *DEADLINE, "--record", str(d / "bag"), timeout=900)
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
    assert types[f"{ns}/fleet/roster"] == "av_msgs/msg/FleetRoster" and types[f"{ns}/clock"] == "rosgraph_msgs/msg/Clock"
    (ep,) = res["episodes"]
    assert ep["steps"] == 750 and counts[f"{ns}/fleet/roster"] == counts[f"{ns}/clock"] == 750
    cmds = sum(n for t, n in counts.items() if t.endswith("/accel_cmd"))
    obs = sum(n for t, n in counts.items() if t.endswith("/observation"))
    # lockstep without loss: one observation per bound slot and step, each answered once, the
    # last step's commands included
    assert ep["commands_missing"] == 0 and cmds == obs == ep["commands_applied"] > 0
    assert res["record"] == {"path": str(d / "bag"), "messages": sum(counts.values())}


def test_the_bag_says_jazzy_and_each_topics_offered_qos_as_ros2_bag_record_does(recorded):
    import yaml
    from rosbags.interfaces import QosDurability, QosHistory, QosReliability
    from rosbags.rosbag2 import Reader

    d, res = recorded
    meta = yaml.safe_load((d / "bag" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["ros_distro"] == "jazzy" and meta["version"] == 9
    qos = {t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
           for t in meta["topics_with_message_count"]}
    infinite = {"sec": 9223372036, "nsec": 854775807}
    for topic, profiles in qos.items():
        # what the ROS graph reports of the fleet's publishers: reliable, volatile, history not carried
        assert profiles == [{"history": "unknown", "depth": 0, "reliability": "reliable", "durability": "volatile",
                             "deadline": infinite, "lifespan": infinite, "liveliness": "automatic",
                             "liveliness_lease_duration": infinite, "avoid_ros_namespace_conventions": False}], topic
    with Reader(d / "bag") as reader:  # the MCAP file's own copy: its channels and embedded metadata
        assert reader.ros_distro == "jazzy"
        for c in reader.connections:
            (q,) = c.ext.offered_qos_profiles
            assert (q.history, q.reliability, q.durability) == (QosHistory.UNKNOWN, QosReliability.RELIABLE,
                                                                QosDurability.VOLATILE)
    (mcap,) = (d / "bag").glob("*.mcap")
    assert b"ros_distro: jazzy" in mcap.read_bytes() and b"ros_distro: rosbags" not in mcap.read_bytes()


def test_bag_info_and_metrics_reproduce_the_run(recorded):
    d, res = recorded
    info = avfleet({}, "bag", "info", str(d / "bag"), "--json", str(d / "info.json"))
    assert info.returncode == 0, info.stderr
    facts = json.loads((d / "info.json").read_text())
    assert facts["episodes"] == [0] and facts["policies"] == {res["policy_hash"]: res["episodes"][0]["commands_applied"]}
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
        replay = spawn("avfleet.cli", "replay", str(tmp_path / "bag"), "--rate", "2", "--wait-for-subscribers",
                       name="replay")
        spin_until(executor, lambda: replay.poll() is not None, 120, f"the replay ({replay.log_path})")
        spin_until(executor, lambda: len(got) >= len(recorded), 10, "the last commands")
    assert replay.returncode == 0, replay.log_path.read_text()[-2000:]
    assert got == recorded


def test_replay_plays_at_once_and_waits_for_subscribers_only_when_asked(recorded, ros_env, tmp_path):
    d, res = recorded
    ns = res["namespace"]
    played = avfleet(ros_env, "replay", str(d / "bag"), "--topics", "fleet/roster", "--rate", "1000",
                     "--json", str(tmp_path / "played.json"))
    assert played.returncode == 0, played.stderr
    assert json.loads((tmp_path / "played.json").read_text())["messages"] == 750
    waited = avfleet(ros_env, "replay", str(d / "bag"), "--topics", "fleet/roster", "--wait-for-subscribers",
                     "--wait", "1")
    assert waited.returncode == 2 and f"no subscriber within 1 s on {ns}/fleet/roster" in waited.stderr


def test_a_fleet_keeps_its_own_clock_across_episodes_and_stamps_its_messages_with_it(ros_env, tmp_path):
    """Two episodes in threads mode: the clock is ``<ns>/clock`` (nothing on the root /clock), runs on
    from one episode into the next, one tick per control step; every roster, observation and command
    carries the tick of its step; a user's node on sim time, remapped to the fleet's clock, follows it."""
    import subprocess

    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from rosutil import ros_node

    from fleet_bags import read_messages
    from fleet_contract import topics

    ns, horizon = "/clocked", 30
    policy = make_policy(tmp_path / "policy")
    heard = {"/clock": [], f"{ns}/clock": []}
    # best effort: it hears a clock published either way
    qos = QoSProfile(depth=topics.DEPTH, reliability=ReliabilityPolicy.BEST_EFFORT)
    with ros_node("clock_watch") as (node, executor):
        for name, got in heard.items():
            node.create_subscription(Clock, name, lambda m, got=got: got.append(m.clock.sec), qos)
        user = rclpy.create_node("clock_user", namespace=ns, context=node.context,
                                 parameter_overrides=topics.sim_time(), cli_args=topics.sim_time_args())
        executor.add_node(user)
        run = subprocess.Popen([str(AVFLEET), "run", "--out", str(tmp_path / "run"), "--scenario", "merge2",
                                "--horizon", str(horizon), "--episodes", "2", "--pool", "4", "--mode", "threads",
                                "--seed", "5", "--policy", str(policy), "--namespace", ns, *DEADLINE,
                                "--record", str(tmp_path / "bag")], env=ros_env, stdin=subprocess.DEVNULL,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            user_times = set()
            while run.poll() is None:
                executor.spin_once(timeout_sec=0.05)
                user_times.add(user.get_clock().now().nanoseconds)
        finally:
            stderr = run.communicate(timeout=120)[1]
    assert run.returncode == 0, stderr[-3000:]
    res = json.loads((tmp_path / "run" / "results.json").read_text())
    assert [ep["sim_time"] for ep in res["episodes"]] == [horizon * 1.0] * 2  # merge2's control step: 1 s
    starts = [0.0, res["episodes"][0]["sim_time"]]  # the second episode's clock runs on from the first's
    ticks = [(m.clock.sec, m.clock.nanosec) for _, _, m in read_messages(tmp_path / "bag", {f"{ns}/clock"})]
    expected = [(int(start + s), 0) for start, ep in zip(starts, res["episodes"]) for s in range(ep["steps"])]
    assert ticks == expected and len(ticks) == 2 * horizon  # one tick per 1 s control step, monotonic
    assert heard["/clock"] == [] and heard[f"{ns}/clock"]  # the fleet's clock is its own
    assert {t // 10**9 for t in user_times} - {0} <= {sec for sec, _ in ticks} and max(user_times) > 0

    stamps, obs_stamps, cmds = {}, {}, 0
    for topic, _, m in read_messages(tmp_path / "bag"):
        if topic.endswith("/clock"):
            continue
        stamp = (m.header.stamp.sec, m.header.stamp.nanosec)
        assert m.header.frame_id == topics.FRAME_ID
        key = (m.episode, m.step)
        if topic.endswith("/fleet/roster"):
            stamps[key] = stamp
        elif topic.endswith("/observation"):
            obs_stamps[(*key, m.slot)] = stamp
        else:
            assert stamp == obs_stamps[(*key, m.slot)]  # a command carries its observation's header
            cmds += 1
    assert [stamps[(e, s)] for e, ep in enumerate(res["episodes"]) for s in range(ep["steps"])] == ticks
    assert all(stamp == stamps[(e, s)] for (e, s, _), stamp in obs_stamps.items())
    # threads mode is lossless too: every command the run applied is in the bag
    assert cmds == len(obs_stamps) == sum(ep["commands_applied"] for ep in res["episodes"]) > 0
