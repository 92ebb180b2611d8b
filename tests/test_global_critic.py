"""The centralised critic (``--critic global``): the global state against libsumo's own figures, the
critic's network and update, that the actor cannot reach the critic's inputs, and training with it
(a short merge2 run that checkpoints and resumes; the toy road for the exact resume)."""

from __future__ import annotations

import csv
import inspect
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from training_util import value_update_here_and_in_worker_0

from fleet_policy import ObservationSpec, build_net, load_checkpoint
from merge_scenario import MergeSimulation, get_scenario
from merge_scenario.global_state import COUNT_SCALE, SCALARS, VEHICLE_COLUMNS, encode, entrances, lane_classes
from merge_scenario.network import network_info, scenario_files
from training import objective, ppo, value_update
from training.batch import VEHICLE_BUCKET, make_batch
from training.compiled import Compiled
from training.config import ConfigError
from training.global_critic import build_critic, global_values
from training.rollout import Job, numpy_actor, run_episode
from training.toy import FEATURE_NAMES, ToyRoad

ROOT = Path(__file__).resolve().parents[1]
AVFLEET = str(Path(sys.executable).with_name("avfleet"))
GLOBAL_KEYS = ("global_vehicles", "global_mask", "global_scalars")


def _cli(*args, timeout=600):
    return subprocess.run([AVFLEET, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


# -- the global state ------------------------------------------------------------------------------
def test_encode_by_hand():
    g = encode([100.0, 0.0, 50.0], [0, 1, 2], [15.0, 0.0, 30.0], [True, False, False], [7, 2], road_length=200.0)
    assert g.vehicles.dtype == np.float32 and g.vehicles.shape == (3, len(VEHICLE_COLUMNS))
    np.testing.assert_array_equal(g.vehicles, np.array([[0.5, 0.5, 1, 1, 0, 0],
                                                        [0.0, 0.0, 0, 0, 1, 0],
                                                        [0.25, 1.0, 0, 0, 0, 1]], np.float32))
    assert len(g.scalars) == len(SCALARS)
    np.testing.assert_allclose(g.scalars[:5], [0.03, 0.01, 0.07, 0.02, 0.0], rtol=1e-6)
    assert not g.scalars[5:].any()
    empty = encode([], [], [], [], [], road_length=200.0)
    assert empty.vehicles.shape == (0, len(VEHICLE_COLUMNS)) and not empty.scalars.any()
    with pytest.raises(ValueError, match="one value per vehicle"):
        encode([1.0], [0, 0], [1.0], [False], [], 200.0)
    with pytest.raises(ValueError, match="at most 21 entrances"):
        encode([], [], [], [], [0] * 22, 200.0)


def test_lane_classes_and_entrances_of_a_two_ramp_highway(cache_dir):
    net = network_info(str(scenario_files(get_scenario("merge2-x2")).net))
    cls = {lane: ("main", "ramp", "merge")[k] for lane, k in lane_classes(net).items()}
    assert set(cls) == set(net.lane_length)
    for lane in ("inflow_highway_0", "left_0", "left2_0", ":right_0_0"):
        assert cls[lane] == "main", lane
    for lane in ("inflow_merge_0", "bottom_0", "inflow_merge2_0", "bottom2_0", ":bottom_0_0"):
        assert cls[lane] == "ramp", lane
    for lane in ("center_0", "center2_0", ":center_0_0", ":center_1_0", ":center2_0_0"):
        assert cls[lane] == "merge", lane
    e = entrances(net)
    assert (e["highway"], e["ramp"], e["ramp2"], e["from_left2"], e["from_bottom2"]) == (0, 1, 2, 0, 2)


def test_global_state_of_a_sumo_step_matches_libsumo():
    """merge2, IDM, then the AVs on the entrance edge brake so that a queue builds up: every vehicle in
    the network (humans included) is a row with libsumo's speed, position and road, and the queue
    scalars count libsumo's pending vehicles by their route."""
    import libsumo

    edge_class = {"inflow_highway": "main", "left": "main", ":left": "main", "inflow_merge": "ramp",
                  "bottom": "ramp", ":bottom": "ramp", "center": "merge", ":center": "merge"}
    with MergeSimulation(get_scenario("merge2", horizon=300)) as sim:
        sim.reset(3)
        for k in range(150):
            obs = sim.observations()
            sim.step({v: -1.5 for v, o in obs.items() if o.edge == "inflow_highway"} if k >= 100 else {})
        g = sim.global_state()
        assert sim.global_state() is g  # read once per step
        ids = libsumo.vehicle.getIDList()
        assert len(ids) == libsumo.vehicle.getIDCount() > 5
        assert sorted(ids) == sorted(sim.vehicle_ids)
        rows = dict(zip(sim.vehicle_ids, g.vehicles))  # in the network's departure order
        assert len(g.vehicles) == len(ids)
        road = max(sim.net.exit_distance.values())
        for vid in ids:
            pos, speed, av, *one_hot = rows[vid]
            lane = libsumo.vehicle.getLaneID(vid)
            assert pos * road == pytest.approx(sim.net.exit_distance[lane] - libsumo.vehicle.getLanePosition(vid),
                                               abs=1e-3)
            assert speed * 30 == pytest.approx(libsumo.vehicle.getSpeed(vid), abs=1e-5)
            assert av == (libsumo.vehicle.getTypeID(vid) == "rl")
            road_id = libsumo.vehicle.getRoadID(vid)
            expected = edge_class[road_id if not road_id.startswith(":") else road_id.rsplit("_", 1)[0]]
            assert one_hot == [float(c == expected) for c in ("main", "ramp", "merge")], (vid, road_id)
        humans = sum(libsumo.vehicle.getTypeID(v) == "human" for v in ids)
        assert humans > 0 and g.scalars[0] * COUNT_SCALE == pytest.approx(len(ids))
        assert g.scalars[1] * COUNT_SCALE == pytest.approx(len(ids) - humans)
        queue = Counter(libsumo.vehicle.getRouteID(v) for v in libsumo.simulation.getPendingVehicles())
        assert queue["highway"] > 0  # the braking AVs held the entrance
        assert g.scalars[2] * COUNT_SCALE == pytest.approx(queue["highway"])
        assert g.scalars[3] * COUNT_SCALE == pytest.approx(queue["ramp"])
        assert not g.scalars[4:].any()  # merge2 has one ramp
        sim.step({})
        assert sim.global_state() is not g  # the next step's


# -- the critic ------------------------------------------------------------------------------------
def _toy_batch(episodes=3):
    net = build_net(ppo.PolicyConfig(), ObservationSpec(FEATURE_NAMES))
    env = ToyRoad()
    trajs = [run_episode(env, numpy_actor(net), Job(e, 40 + e, e, global_state=True), (-1.5, 1.5))
             for e in range(episodes)]
    b = make_batch(trajs)
    b.add_graphs(net)
    return net, trajs, b


def test_toy_trajectories_record_their_global_states_and_the_batch_pads_them():
    _, trajs, b = _toy_batch()
    for t in trajs:
        assert len(t.global_counts) == t.steps and t.global_scalars.shape == (t.steps, len(SCALARS))
        assert np.array_equal(t.global_counts, t.counts)  # on the toy road every vehicle is an AV
        assert len(t.final_global.vehicles) == len(t.final_obs)
    assert b.global_vehicles.shape[1] % VEHICLE_BUCKET == 0
    assert torch.equal(b.global_mask.sum(1), b.global_counts)
    assert not b.global_vehicles[~b.global_mask].any()
    assert set(b.tensors()).isdisjoint(GLOBAL_KEYS)  # what the policy's half is cut from


def test_popart_step_keeps_the_critics_values():
    _, _, b = _toy_batch(1)
    critic = build_critic(0)
    mb = b.global_minibatch(torch.arange(len(b)), b.global_vehicles.shape[1])
    before = global_values(critic, mb)
    critic.set_value_normalisation(40.0, 7.0)
    torch.testing.assert_close(global_values(critic, mb), before, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(critic.value(*mb.values(), normalised=True), (before - 40.0) / 7.0,
                               rtol=1e-5, atol=1e-4)


def test_compiled_critic_equals_the_eager_one_in_bucketed_chunks():
    _, _, b = _toy_batch()
    critic = build_critic(1)
    critic.set_value_normalisation(3.0, 2.0, preserve=False)
    with torch.no_grad():
        expected = critic.value(b.global_vehicles, b.global_mask, b.global_scalars)
    compiled = ppo.old_values(critic, b, Compiled(global_values, True), bucketed=True, chunk=16, critic="global")
    torch.testing.assert_close(compiled, expected, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(ppo.old_values(critic, b, global_values, chunk=50, critic="global"), expected)
    mb = b.global_minibatch(torch.arange(32), VEHICLE_BUCKET)
    ret = torch.randn(32)
    grads = []
    for f in (value_update.global_critic_loss, torch.compile(value_update.global_critic_loss, dynamic=False)):
        critic.zero_grad(set_to_none=True)
        f(critic, mb, torch.zeros(32), ret, None).backward()
        grads.append([p.grad.clone() for p in critic.parameters()])
    for eager, comp in zip(*grads):
        torch.testing.assert_close(comp, eager, rtol=1e-4, atol=1e-6)


def test_global_value_update_runs_the_same_in_worker_0():
    net, _, b = _toy_batch()
    critic = build_critic(2)
    opt = torch.optim.Adam(critic.parameters(), lr=1e-3, eps=1e-5, fused=True)
    perms = torch.stack([torch.randperm(len(b), generator=torch.Generator().manual_seed(e)) for e in range(2)])
    cfg = ppo.PPOConfig(minibatch_steps=32, compile=False, critic="global")
    job = value_update.value_job(critic, opt, b, torch.zeros(len(b)), torch.randn(len(b)), perms, len(b) // 32, cfg)
    assert job.critic == "global" and set(job.inputs) == set(GLOBAL_KEYS)
    local, remote = value_update_here_and_in_worker_0(net, job)
    assert local.mean_loss == remote.mean_loss > 0
    assert set(local.weights) == {k for k, _ in critic.named_parameters()}
    for k, w in local.weights.items():
        assert torch.equal(w, remote.weights[k]), k
        assert not torch.equal(w, job.weights[k]), k  # it learned
    value_update.apply_result(critic, opt, local)
    assert float(opt.state[critic.vf_head.weight]["step"]) == 2 * (len(b) // 32)


# -- the actor cannot reach it ---------------------------------------------------------------------
def test_the_actor_cannot_reach_the_global_state(tmp_path):
    """The policy's checkpoint is the same network with or without the critic; the actor's forward
    pass takes no global input; and the policy's loss on a minibatch that carries the global states
    has no gradient with respect to them (it would, were they wired into the actor)."""
    runs = {c: ppo.train(ppo.PPOConfig(scenario="toy", timesteps=240, seed=3, out=str(tmp_path / c), workers=0,
                                       episodes_per_iter=2, minibatch_steps=32, update_epochs=1, progress=False,
                                       compile=False, critic=c))
            for c in ("local", "global")}
    shapes = {c: {k: tuple(v.shape) for k, v in load_checkpoint(r["policy"]).net.state_dict().items()}
              for c, r in runs.items()}
    assert shapes["global"] == shapes["local"]
    assert load_checkpoint(runs["global"]["policy"]).training["hyperparameters"]["critic"] == "global"
    assert set(torch.load(tmp_path / "global" / ppo.STATE_FILE, weights_only=True)["critic"]) == set(
        build_critic(0).state_dict())  # the critic is in the trainer's state only

    net, _, b = _toy_batch()
    for fn in (net.forward, net.forward_one):
        assert not any("global" in p for p in inspect.signature(fn).parameters)
    idx = torch.arange(32)
    mb = {**b.minibatch(idx), **b.global_minibatch(idx, b.global_vehicles.shape[1])}
    for k in ("global_vehicles", "global_scalars"):
        mb[k] = mb[k].clone().requires_grad_(True)
    old_logp = ppo.D.joint_log_prob(mb["actions"], mb["old_mean"], mb["old_lv"], mb["ctl"])
    loss, _ = objective.policy_loss(net, mb, old_logp, mb["old_mean"], mb["old_lv"], torch.randn(32), torch.tensor(0.2),
                              0.3, 0.01)
    loss.backward()
    assert any(p.grad is not None for p in net.parameters())
    assert mb["global_vehicles"].grad is None and mb["global_scalars"].grad is None


# -- training with it ------------------------------------------------------------------------------
def test_a_global_critic_run_resumes_exactly(tmp_path):
    base = dict(scenario="toy", seed=3, workers=0, episodes_per_iter=2, minibatch_steps=32, update_epochs=2,
                progress=False, compile=False, critic="global")
    whole = ppo.train(ppo.PPOConfig(timesteps=480, out=str(tmp_path / "whole"), **base))
    ppo.train(ppo.PPOConfig(timesteps=240, out=str(tmp_path / "part"), **base))
    resumed = ppo.train(ppo.PPOConfig(timesteps=480, out=str(tmp_path / "part"), resume=True, **base))
    assert resumed["iterations"] == whole["iterations"] == 4
    assert resumed["policy_hash"] == whole["policy_hash"]
    with pytest.raises(ppo.TrainingError, match="critic was 'global', now 'local'"):
        ppo.train(ppo.PPOConfig(timesteps=720, out=str(tmp_path / "part"), resume=True, **(base | {"critic": "local"})))


def test_a_bad_critic_is_refused_naming_the_choices(tmp_path):
    with pytest.raises(ConfigError, match="critic: must be one of local, global, got 'central'"):
        ppo.PPOConfig(scenario="toy", timesteps=10, critic="central")
    r = _cli("train", "--scenario", "toy", "--timesteps", "10", "--out", str(tmp_path / "x"), "--critic", "central")
    assert r.returncode == 2 and "--critic" in r.stderr and "'local'" in r.stderr and "'global'" in r.stderr
    assert not (tmp_path / "x").exists()


def test_a_short_merge2_training_with_the_global_critic_checkpoints_and_resumes(tmp_path):
    out = tmp_path / "gc"
    args = ["train", "--scenario", "merge2", "--critic", "global", "--episodes-per-iter", "2", "--workers", "1",
            "--horizon", "300", "--seed", "0", "--out", str(out), "--no-progress", "--no-compile"]
    r = _cli(*args, "--timesteps", "1200")
    assert r.returncode == 0, r.stderr[-3000:]
    r = _cli(*args, "--timesteps", "3000", "--resume")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resuming" in r.stderr + r.stdout
    with open(out / "progress.csv", newline="") as f:
        progress = list(csv.DictReader(f))
    assert [int(row["iteration"]) for row in progress] == [1, 2, 3, 4, 5]
    assert int(progress[-1]["timesteps"]) == 3000
    assert all(np.isfinite(float(row["value_loss"])) for row in progress)
    assert json.loads((out / "config.json").read_text())["critic"] == "global"
    policy = load_checkpoint(out / "policy")
    assert policy.training["hyperparameters"]["critic"] == "global"
    state = torch.load(out / ppo.STATE_FILE, weights_only=True)
    assert state["iteration"] == 5 and set(state["critic"]) == set(build_critic(0).state_dict())
