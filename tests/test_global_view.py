"""The centralised upper bound (``--view global``): the actor reads the global state (and a local one
does not), the fleet refuses its checkpoint while in-process evaluation runs it, training with it
(the toy road for the exact resume, a short merge2 run through the CLI), and its headroom row."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from experiments import headroom
from fleet_control.policy_loading import load_for_controller
from fleet_policy import (
    ActionSpec,
    CheckpointError,
    ConfigError,
    Policy,
    PolicyConfig,
    load_checkpoint,
    save_checkpoint,
)
from fleet_policy import config as policy_config
from merge_scenario import ACCEL_BOUNDS, FEATURE_NAMES
from training import config as training_config
from training import objective, ppo
from training.batch import AV_BUCKET, VEHICLE_BUCKET, make_batch, pad_batch, width_of
from training.global_view import build_policy_net, global_input, global_view_actor, load_policy
from training.rollout import Job, numpy_actor, run_episode
from training.toy import ToyRoad

ROOT = Path(__file__).resolve().parents[1]
AVFLEET = str(Path(sys.executable).with_name("avfleet"))
PERIODIC = ROOT / "checkpoints" / "demand" / "merge2_attention_s0" / "policy"  # saved before the option


def _cli(*args, timeout=600, env=None):
    return subprocess.run([AVFLEET, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)


def _global_policy(seed=0, head_gain=1.0) -> Policy:
    """A fresh global-view policy; ``head_gain`` widens the action head's small initial weights so that
    its inputs move the actions visibly."""
    policy = Policy.create(PolicyConfig(view="global"), FEATURE_NAMES, ActionSpec(*ACCEL_BOUNDS), seed=seed,
                           build=build_policy_net, training={"scenario": "merge2", "steps": 0, "seed": seed})
    with torch.no_grad():
        policy.net.pi_head.weight.mul_(head_gain)
    return policy


class QueuedToyRoad(ToyRoad):
    """The toy road whose global state reports a queue at the highway's entrance: the same vehicles,
    observations and dynamics, another global state."""

    def global_state(self):
        g = super().global_state()
        g.scalars[2] = 0.5
        return g


def test_the_views_are_fleet_policys():
    assert training_config.VIEWS == policy_config.VIEWS
    assert training_config.SAVED_BEFORE["view"] == "local" and "view" in ppo.PPOConfig.RESUME_KEYS
    assert ppo.PPOConfig(scenario="toy", timesteps=1).view == "local"


# -- what the actor reads --------------------------------------------------------------------------
def test_only_a_global_view_actor_follows_the_global_state():
    """Same road, same seed, only the global state differs: a global-view actor's actions change from
    the first step on, a local one's trajectory is identical (reading the global state changes nothing)."""
    net = _global_policy(head_gain=100.0).net
    local = ppo.Policy.create(PolicyConfig(), FEATURE_NAMES, seed=0).net
    job = Job(0, 40, 0, deterministic=True, global_state=True)
    trajs = {}
    for road in (ToyRoad, QueuedToyRoad):
        trajs["global", road] = run_episode(road(), global_view_actor(net), dataclasses.replace(job, view="global"),
                                            ACCEL_BOUNDS)
        trajs["local", road] = run_episode(road(), numpy_actor(local), job, ACCEL_BOUNDS)
    assert np.array_equal(trajs["local", ToyRoad].means, trajs["local", QueuedToyRoad].means)
    assert not np.array_equal(trajs["local", ToyRoad].global_scalars, trajs["local", QueuedToyRoad].global_scalars)
    a, b = trajs["global", ToyRoad], trajs["global", QueuedToyRoad]
    first = slice(0, int(a.counts[0]))  # the first step's AVs, with the same observations on both roads
    assert a.counts[0] > 0 and np.array_equal(a.obs[first], b.obs[first])
    assert not np.allclose(a.means[first], b.means[first])


def test_the_global_context_is_joined_to_every_avs_trunk_before_the_head():
    """By construction: the head reads [trunk, encoder(global state)]; with the context's half of the head
    at zero the actor is the local attention policy with the same trunk and head."""
    net = _global_policy(seed=1, head_gain=50.0).net
    local = ppo.Policy.create(PolicyConfig(), FEATURE_NAMES, seed=1).net
    rng = np.random.default_rng(0)
    obs, pos = torch.from_numpy(rng.random((1, 6, 5)).astype(np.float32)), torch.from_numpy(rng.random((1, 6)) * 900)
    road = ToyRoad()
    road.reset(3)
    g = global_input(road.global_state())
    with torch.no_grad():
        out = net(obs, pos, global_state=g)
        x = net.normalise(obs)
        classes, ctx = net.graph(pos, torch.ones(1, 6, dtype=torch.bool))
        trunk = net.pi(x, x, classes, ctx)
        context = net.pi_global(*g)
        raw = torch.cat([trunk, context[:, None].expand(-1, 6, -1)], -1) @ net.pi_head.weight.T + net.pi_head.bias
        torch.testing.assert_close(out.mean, raw[..., 0])
        hidden = net.config.hidden
        net.pi_head.weight[:, hidden:] = 0.0
        local.pi.load_state_dict(net.pi.state_dict())
        local.pi_head.weight.copy_(net.pi_head.weight[:, :hidden])
        local.pi_head.bias.copy_(net.pi_head.bias)
        torch.testing.assert_close(net(obs, pos, global_state=g).mean, local(obs, pos).mean)
    with pytest.raises(ValueError, match="needs each step's global state"):
        net(obs, pos)
    with pytest.raises(ValueError, match="not from one vehicle's context"):
        net.forward_one(obs[0], pos[0])


def test_the_policy_loss_reads_the_global_states_the_workers_acted_on():
    """The update sees what the actor saw: on the batch of its own episodes the policy's Gaussians equal
    the recorded behaviour ones (ratio 1), and the loss has a gradient with respect to the global states."""
    net = _global_policy(seed=2, head_gain=20.0).net
    trajs = [run_episode(ToyRoad(), global_view_actor(net), Job(e, 40 + e, e, global_state=True, view="global"),
                         ACCEL_BOUNDS) for e in range(2)]
    b = make_batch(trajs)
    b.add_graphs(net)
    cfg = ppo.PPOConfig(scenario="toy", timesteps=1, minibatch_steps=32, compile=False, view="global")
    per_step = {**b.tensors(), "adv": torch.zeros(len(b))}
    n_mb = len(b) // 32
    mbs = list(ppo.policy_minibatches(cfg, b, per_step, torch.randperm(len(b)), n_mb))
    assert len(mbs) == n_mb
    for mb in mbs:
        with torch.no_grad():
            out = net(mb["obs"], mb["pos"], mb["mask"], graph=mb["pi_graph"],
                      global_state=(mb["global_vehicles"], mb["global_mask"], mb["global_scalars"]))
        torch.testing.assert_close(out.mean, mb["old_mean"], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(out.log_var, mb["old_lv"], rtol=1e-5, atol=1e-6)
    mb = mbs[0]
    mb["global_vehicles"] = mb["global_vehicles"].clone().requires_grad_(True)
    old_logp = ppo.D.joint_log_prob(mb["actions"], mb["old_mean"], mb["old_lv"], mb["ctl"])
    loss, stats = objective.policy_loss(net, mb, old_logp, mb["old_mean"], mb["old_lv"], torch.randn(32),
                                  torch.tensor(0.2), 0.3, 0.0)
    assert float(stats[3]) == pytest.approx(0.0, abs=1e-6)  # approx_kl: the same Gaussians
    loss.backward()
    assert mb["global_vehicles"].grad is not None and mb["global_vehicles"].grad.abs().sum() > 0


def test_the_compiled_policy_loss_equals_the_eager_one_on_bucketed_minibatches():
    """Training compiles the policy's loss; each minibatch's global states are cut to a bucketed width."""
    net = _global_policy(seed=3, head_gain=20.0).net
    trajs = [run_episode(ToyRoad(), global_view_actor(net), Job(e, 50 + e, e, global_state=True, view="global"),
                         ACCEL_BOUNDS) for e in range(2)]
    b = make_batch(trajs)
    b.add_graphs(net)
    b = pad_batch(b, width_of(b.counts, bucketed=True))
    cfg = ppo.PPOConfig(scenario="toy", timesteps=1, minibatch_steps=32, compile=True, view="global")
    per_step = {**b.tensors(), "adv": torch.randn(len(b))}
    mb = next(iter(ppo.policy_minibatches(cfg, b, per_step, torch.randperm(len(b)), 1)))
    assert mb["global_vehicles"].shape[1] % VEHICLE_BUCKET == 0 and mb["obs"].shape[1] % AV_BUCKET == 0
    old_logp = ppo.D.joint_log_prob(mb["actions"], mb["old_mean"], mb["old_lv"], mb["ctl"])
    results = []
    for f in (objective.policy_loss, torch.compile(objective.policy_loss, dynamic=False)):
        net.zero_grad(set_to_none=True)
        loss, stats = f(net, mb, old_logp, mb["old_mean"], mb["old_lv"], mb["adv"], torch.tensor(0.2), 0.3, 0.0)
        loss.backward()
        results.append([stats] + [p.grad.clone() for p in net.parameters() if p.grad is not None])
    assert net.pi_global.rows[0].weight.grad is not None
    for eager, compiled in zip(*results):
        torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-6)


# -- the checkpoint: the fleet refuses it, in-process evaluation runs it ----------------------------
def test_the_fleet_refuses_a_global_view_checkpoint_and_in_process_loading_keeps_its_hash(tmp_path):
    policy = _global_policy()
    ckpt = tmp_path / "gv"
    content_hash = save_checkpoint(ckpt, policy)
    assert json.loads((ckpt / "policy.json").read_text())["architecture"]["view"] == "global"
    message = "a global-view policy needs the whole road; it runs in-process only"
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(ckpt)
    with pytest.raises(CheckpointError, match=message):
        load_for_controller(str(ckpt), FEATURE_NAMES, ACCEL_BOUNDS)
    with pytest.raises(ConfigError, match=message):
        Policy.create(PolicyConfig(view="global"), FEATURE_NAMES)
    loaded = load_policy(ckpt, FEATURE_NAMES, ActionSpec(*ACCEL_BOUNDS))
    assert loaded.content_hash == content_hash and loaded.config.view == "global"
    env = {**os.environ, "ROS_LOG_DIR": str(tmp_path / "ros_log")}
    r = _cli("run", "--policy", str(ckpt), "--horizon", "20", "--out", str(tmp_path / "run"), timeout=120, env=env)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr


def test_a_local_checkpoint_loads_as_before():
    """The marker is absent from a local policy's architecture, so its metadata and hash are unchanged."""
    meta = json.loads((PERIODIC / "policy.json").read_text())
    assert "view" not in meta["architecture"]
    for load in (load_checkpoint, load_policy):
        policy = load(PERIODIC)
        assert policy.policy_hash == "ba3cd5c5c7d911e3" and policy.config.view == "local"
        assert "view" not in policy.config.to_dict()


def test_bad_views_are_refused():
    with pytest.raises(ConfigError, match="view must be one of"):
        PolicyConfig(view="central")
    with pytest.raises(ConfigError, match="needs arch 'attention'"):
        PolicyConfig(arch="mlp", view="global")
    with pytest.raises(ConfigError, match="unknown keys"):
        PolicyConfig.from_dict({**PolicyConfig().to_dict(), "roads": 2})
    assert PolicyConfig.from_dict(PolicyConfig(view="global").to_dict()).view == "global"
    with pytest.raises(training_config.ConfigError, match="view: must be one of local, global, got 'central'"):
        ppo.PPOConfig(scenario="toy", timesteps=10, view="central")
    with pytest.raises(training_config.ConfigError, match="view: global needs --arch attention"):
        ppo.PPOConfig(scenario="merge2", timesteps=10, arch="mlp", view="global")


def test_a_bad_view_is_refused_on_the_command_line_naming_the_choices(tmp_path):
    r = _cli("train", "--scenario", "toy", "--timesteps", "10", "--out", str(tmp_path / "x"), "--view", "central")
    assert r.returncode == 2 and "--view" in r.stderr and "'local'" in r.stderr and "'global'" in r.stderr
    assert not (tmp_path / "x").exists()


def test_eval_runs_a_global_view_policy_in_process_on_sumo(tmp_path):
    ckpt = tmp_path / "gv"
    save_checkpoint(ckpt, _global_policy())
    r = _cli("eval", "--scenario", "merge2", "--policy", str(ckpt), "--episodes", "1", "--horizon", "60",
             "--seed", "0", "--no-progress", "--json", str(tmp_path / "e.json"))
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((tmp_path / "e.json").read_text())
    assert res["evaluation"] == "batched" and res["policy_hash"] == load_policy(ckpt).policy_hash
    assert res["episodes"][0]["steps"] == 60 and res["episodes"][0]["max_avs"] > 0
    r = _cli("eval", "--scenario", "merge2", "--policy", str(ckpt), "--episodes", "1", "--horizon", "10",
             "--pool", "5", "--no-progress")
    assert r.returncode == 2 and "--pool" in r.stderr


# -- training with it ------------------------------------------------------------------------------
def test_a_global_view_run_resumes_exactly(tmp_path):
    base = dict(scenario="toy", seed=3, workers=0, episodes_per_iter=2, minibatch_steps=32, update_epochs=2,
                progress=False, compile=False, view="global")
    whole = ppo.train(ppo.PPOConfig(timesteps=480, out=str(tmp_path / "whole"), **base))
    ppo.train(ppo.PPOConfig(timesteps=240, out=str(tmp_path / "part"), **base))
    resumed = ppo.train(ppo.PPOConfig(timesteps=480, out=str(tmp_path / "part"), resume=True, **base))
    assert resumed["iterations"] == whole["iterations"] == 4
    assert resumed["policy_hash"] == whole["policy_hash"]
    policy = load_policy(whole["policy"])
    assert policy.config.view == "global" and policy.training["hyperparameters"]["view"] == "global"
    with pytest.raises(ppo.TrainingError, match="view was 'global', now 'local'"):
        ppo.train(ppo.PPOConfig(timesteps=720, out=str(tmp_path / "part"), resume=True, **(base | {"view": "local"})))


def test_a_short_merge2_training_with_the_global_view_checkpoints_and_resumes(tmp_path):
    out = tmp_path / "gv"
    args = ["train", "--scenario", "merge2", "--view", "global", "--critic", "global", "--episodes-per-iter", "2",
            "--workers", "1", "--horizon", "150", "--seed", "0", "--out", str(out), "--no-progress", "--no-compile",
            "--checkpoint-every", "1"]
    r = _cli(*args, "--timesteps", "600")
    assert r.returncode == 0, r.stderr[-3000:]
    r = _cli(*args, "--timesteps", "900", "--resume")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resuming" in r.stderr + r.stdout
    with open(out / "progress.csv", newline="") as f:
        progress = list(csv.DictReader(f))
    assert [int(row["iteration"]) for row in progress] == [1, 2, 3]
    assert int(progress[-1]["timesteps"]) == 900
    assert json.loads((out / "config.json").read_text())["view"] == "global"
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["iter_00001", "iter_00002", "iter_00003"]
    policy = load_policy(out / "policy")
    assert policy.config.view == "global" and policy.training["hyperparameters"]["view"] == "global"
    assert policy.policy_hash == progress[-1]["policy_hash"]
    with pytest.raises(CheckpointError, match="runs in-process only"):
        load_checkpoint(out / "policy")


# -- the headroom table's upper bound --------------------------------------------------------------
def test_the_upper_bound_row_replaces_not_yet_trained():
    committed = json.loads((ROOT / "studies" / "ablation" / "headroom" / "headroom.json").read_text())
    results = {share: dict(rows) for share, rows in committed["results"].items()}
    for rows in results.values():
        rows[headroom.UPPER_BOUND] = rows["road without the ramp"]
    lines = headroom.table(results, headroom.demand(), committed["seeds"], upper_bound="0123456789abcdef")
    assert not any("not yet trained" in line for line in lines)
    assert "0123456789abcdef, evaluated in-process" in lines[0]
    for share, rows in results.items():
        (line,) = [x for x in lines if x.startswith(f"| {share} | {headroom.UPPER_BOUND} |")]
        assert line.split(" | ")[2] == headroom.cell(rows[headroom.UPPER_BOUND], "outflow_veh_per_hour", rows["IDM"])
        order = [x.split(" | ")[1] for x in lines if x.startswith(f"| {share} |")]
        assert order == [*headroom.MEASURED, headroom.UPPER_BOUND, "the demand"]


def test_headroom_refuses_an_upper_bound_that_is_not_a_global_view_policy(tmp_path):
    for path, says in ((PERIODIC, "a local-view policy"), (tmp_path / "none", "no such checkpoint")):
        r = _cli("headroom", "--sumo-output", str(tmp_path / "sumo"), "--upper-bound", str(path), timeout=120)
        assert r.returncode == 2 and "--upper-bound" in r.stderr and says in r.stderr, r.stderr
        assert not list((tmp_path / "sumo").rglob("summary.xml"))  # refused before any episode


def test_the_upper_bound_is_measured_in_process_and_checked_against_sumo(tmp_path):
    policy = _global_policy()
    row = headroom.measure_policy(policy, 0.333, [5000], tmp_path)
    assert set(row) == {*headroom.KEYS, "ci95"} and row["outflow_veh_per_hour"] > 0
    (summary,) = tmp_path.rglob("summary.xml")  # SUMO's own figures, which the row was checked against
    assert summary.parent.name == "episode_000_seed_5000"
