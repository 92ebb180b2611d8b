"""The decentralised fleet with real processes: parity with the in-process fleet, faults, Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest
from fleet_util import AVFLEET, inprocess_episode, make_policy, run_fleet

from fleet_launch import processes
from merge_scenario import outputs
from merge_scenario.metrics import METRIC_KEYS

pytestmark = pytest.mark.ros

EVAL_KEYS = {"scenario", "controller", "episodes", "mean_speed", "outflow_veh_per_hour", "return",
             "policy_hash"}
FLEET_KEYS = {"mode", "pool", "loss", "commands_applied", "commands_missing", "commands_rejected",
              "control_latency_ms", "avs_uncontrolled"}


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    return make_policy(tmp_path_factory.mktemp("policy") / "strong_random")


@pytest.mark.parametrize("mode", [("--mode", "threads"), ("--mode", "processes", "--nodes-per-process", "4")],
                         ids=["threads", "hybrid"])
def test_lockstep_fleet_reproduces_the_inprocess_fleet(ros_env, tmp_path, policy_dir, mode):
    res = run_fleet(ros_env, tmp_path / "run", "--scenario", "merge2", "--horizon", "80",
                    "--pool", "10", *mode, "--seed", "5", "--policy", str(policy_dir),
                    "--sumo-output", str(tmp_path / "sumo"))
    assert EVAL_KEYS | FLEET_KEYS <= res.keys()
    assert res["nodes_per_process"] == (10 if "threads" in mode else 4)
    if "processes" in mode:  # slots 0-3, 4-7, 8-9: three processes
        assert sorted(json.loads((tmp_path / "run" / "pids.json").read_text())["agents"]) == ["0-3", "4-7", "8-9"]
    ref = inprocess_episode(policy_dir, "merge2", 80, 5, 10)
    (ep,) = res["episodes"]
    for key in METRIC_KEYS:
        assert ep[key] == ref[key], key
    assert ref["mean_waiting"] > 0  # the waiting vehicles are in the comparison
    # the bridge wrote SUMO's outputs of the episode
    summary = outputs.read_summary(tmp_path / "sumo" / "episode_000_seed_5" / outputs.SUMMARY_FILE)
    assert summary[-1].time == pytest.approx(79.5)
    assert ep["commands_applied"] == ref["commands_applied"] > 0
    assert res["commands_missing"] == 0 and res["commands_rejected"]["total"] == 0
    assert ep["neighbours_used_max"] > 0
    # A policy that moves cars differently from IDM: the comparison is not vacuous.
    assert ref["mean_speed"] != inprocess_episode(policy_dir, "merge2", 80, 5, 0)["mean_speed"]


def test_processes_mode_short_episode_reports_everything(ros_env, tmp_path, policy_dir):
    res = run_fleet(ros_env, tmp_path / "run", "--scenario", "merge0", "--horizon", "40",
                    "--pool", "4", "--policy", str(policy_dir), "--json", str(tmp_path / "r.json"))
    assert json.loads((tmp_path / "r.json").read_text()) == res
    assert res["mode"] == "processes" and res["pool"] == 4
    assert res["commands_applied"] > 0 and res["commands_missing"] == 0
    assert res["control_latency_ms"]["p50"] > 0
    assert res["controllers_failed"] == []
    for name in ("bridge.log", "agent_0.log", "agent_3.log", "bridge/bridge.json"):
        assert (tmp_path / "run" / name).exists(), name


def test_loss_one_makes_every_node_act_alone(ros_env, tmp_path, policy_dir):
    res = run_fleet(ros_env, tmp_path / "run", "--scenario", "merge2", "--horizon", "50",
                    "--pool", "6", "--mode", "threads", "--loss", "1.0", "--policy", str(policy_dir))
    (ep,) = res["episodes"]
    assert ep["commands_applied"] > 0 and ep["neighbours_used_max"] == 0
    ref = inprocess_episode(policy_dir, "merge2", 50, 0, 6, loss=1.0)
    assert ep["mean_speed"] == ref["mean_speed"]


def _wait_for(path, text, timeout_s, proc=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text():
            return
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"process exited early: {path.read_text()[-2000:]}")
        time.sleep(0.2)
    raise AssertionError(f"{text!r} not in {path} after {timeout_s} s")


def test_killed_agent_falls_back_to_idm_and_the_episode_completes(spawn, tmp_path, policy_dir, fleet_key):
    pool = "3"
    agents = [spawn("avfleet.cli", "agent", "--slot", str(k), "--pool", pool, "--policy", str(policy_dir),
                    "--key-file", fleet_key.path, name=f"agent{k}") for k in range(3)]
    bridge = spawn("avfleet.cli", "bridge", "--scenario", "merge2", "--horizon", "120", "--pool", pool,
                   "--out", str(tmp_path / "bridge"), "--progress", "--deadline", "0.3",
                   "--real-time-factor", "20",  # paced: 90 steps (4.5 s at least) left after the kill
                   "--key-file", fleet_key.path, name="bridge")
    _wait_for(bridge.log_path, "progress 0 30\n", 90, bridge)
    agents[0].send_signal(signal.SIGKILL)
    assert bridge.wait(timeout=120) == 0, bridge.log_path.read_text()[-2000:]
    res = json.loads((tmp_path / "bridge" / "bridge.json").read_text())
    (ep,) = res["episodes"]
    log = bridge.log_path.read_text()
    assert "progress 0 119\n" in log
    assert ep["commands_missing"] > 0 and ep["commands_applied"] > 0
    # said once per outage (per vehicle the dead slot is given), not once per missed step
    warnings = log.count("no command within the 0.3 s lockstep deadline from slot 0 (")
    assert 1 <= warnings < ep["commands_missing"], (warnings, ep["commands_missing"])


# Paced at most 40x real time (merge2's 1 s control step): the 750-step episode lasts 18.75 s at
# least, so it is still running while a test acts on it, however fast the machine.
PACED = ("--real-time-factor", "40")


def test_ctrl_c_stops_the_whole_fleet(ros_env, tmp_path, policy_dir):
    out = tmp_path / "run"
    launcher = subprocess.Popen([str(AVFLEET), "run", "--scenario", "merge2", "--pool", "3", *PACED,
                                 "--policy", str(policy_dir), "--out", str(out)], env=ros_env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        _wait_for(out / "bridge.log", "fleet ready", 90, launcher)
        _wait_for(out / "pids.json", '"bridge"', 30, launcher)  # the bridge can be ready before it is written
        pids = json.loads((out / "pids.json").read_text())
        # the fleet runs under SCHED_BATCH (fleet_launch.processes.batch_scheduling), threads included
        for pid in [pids["bridge"], *pids["agents"].values()]:
            assert {os.sched_getscheduler(int(t)) for t in os.listdir(f"/proc/{pid}/task")} == {os.SCHED_BATCH}
        launcher.send_signal(signal.SIGINT)
        assert launcher.wait(timeout=60) == 130
    finally:
        # a failed check above must not orphan the fleet: SIGINT first, so the launcher stops its children
        processes.stop(launcher, grace_s=20)
    children = [pids["bridge"], *pids["agents"].values()]
    assert children and len(children) == 4
    for pid in children:
        assert not os.path.exists(f"/proc/{pid}") or "Z" in open(f"/proc/{pid}/stat").read().split()[2], pid


def _use_sim_time(node, executor, full_name: str):
    from rclpy.parameter_client import AsyncParameterClient

    client = AsyncParameterClient(node, full_name)
    assert client.wait_for_services(timeout_sec=10.0), full_name
    future = client.get_parameters(["use_sim_time"])
    executor.spin_until_future_complete(future, timeout_sec=10.0)
    (value,) = future.result().values
    return value.bool_value


def test_every_controller_and_its_parameter_services_are_on_the_graph_at_fleet_ready(ros_env, tmp_path, policy_dir):
    """What `ros2 node list` and `ros2 param` see: a tool already on the domain finds every
    controller, in the fleet's namespace, with its parameter services, when the bridge says ready."""
    import rclpy
    from rosutil import ros_node

    from fleet_contract import topics

    ns, pool = "/graph_check", 6
    out = tmp_path / "run"
    with ros_node("graph_tool") as (node, executor):
        launcher = subprocess.Popen([str(AVFLEET), "run", "--scenario", "merge2", "--pool", str(pool), *PACED,
                                     "--policy", str(policy_dir), "--namespace", ns, "--out", str(out)], env=ros_env,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
        try:
            _wait_for(out / "bridge.log", "fleet ready", 120, launcher)
            deadline = time.monotonic() + 2.0  # the tool's own discovery may lag the bridge's a little
            while True:
                executor.spin_once(timeout_sec=0.05)
                nodes = {n for n, s in node.get_node_names_and_namespaces() if s == ns}
                services = {name: {s for s, _ in node.get_service_names_and_types_by_node(name, ns)}
                            for name in nodes if name.startswith("av_controller_")}
                ok = all(f"av_controller_{k}" in nodes and f"{ns}/av_controller_{k}/get_parameters"
                         in services.get(f"av_controller_{k}", set()) for k in range(pool))
                if ok or time.monotonic() > deadline:
                    break
            sim_time = {name: _use_sim_time(node, executor, f"{ns}/{name}")
                        for name in ["sumo_bridge", *(f"av_controller_{k}" for k in range(pool))]}
            # A node of the user's on sim time, remapped to the fleet's clock, follows it: one tick per
            # 1 s control step.
            clock_user = rclpy.create_node("clock_user", namespace=ns, context=node.context,
                                           parameter_overrides=topics.sim_time(), cli_args=topics.sim_time_args())
            executor.add_node(clock_user)
            ticks = set()
            deadline = time.monotonic() + 10.0
            while len(ticks) < 3 and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
                ticks.add(clock_user.get_clock().now().nanoseconds)
        finally:
            processes.stop(launcher, grace_s=20)
    assert ok, (sorted(nodes), services)
    assert "sumo_bridge" in nodes
    assert sim_time == dict.fromkeys(sim_time, True)
    ticks.discard(0)  # before the first /clock message
    assert len(ticks) >= 2 and all(t % 1_000_000_000 == 0 for t in ticks), ticks
    assert {f"_av_controller_{k}_listen" for k in range(pool)} <= nodes  # hidden helpers, named for their job
