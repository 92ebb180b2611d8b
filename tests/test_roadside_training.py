"""Training and in-process evaluation of a policy that hears the roadside unit (`avfleet train --hears
avs+roadside`): rollouts on real SUMO add each step's ramp vehicles as uncontrolled tokens, a vehicle's
own decision (what the fleet runs) reads the same tokens as the batched forward, and a short training
runs, records the option and evaluates both ways."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from fleet_util import avfleet

from fleet_control.comms import CommConfig
from fleet_control.controller import Heard, VehicleController
from fleet_policy import Policy, PolicyConfig
from fleet_policy.config import HEARS as POLICY_HEARS
from fleet_policy.tokens import AV, RAMP
from merge_scenario import FEATURE_NAMES, MergeSimulation, get_scenario
from merge_scenario.roadside import DEFAULT_RANGE_M, RoadsideUnit, ramp_features
from training.config import HEARS, SAVED_BEFORE, ConfigError, PPOConfig
from training.rollout import Job, numpy_actor, run_episode, torch_actor

# A busy ramp (three times Flow's inflow), so that most steps have ramp vehicles in range.
SCENARIO = get_scenario("merge2", horizon=150, ramp_inflow=600)


def roadside_policy(seed: int = 3) -> Policy:
    """A random policy that hears the roadside, with a strong head so that its actions differ."""
    policy = Policy.create(PolicyConfig(hears="avs+roadside"), list(FEATURE_NAMES), seed=seed)
    with torch.no_grad():
        policy.net.pi_head.weight.mul_(100.0)
    return policy


@pytest.fixture(scope="module")
def sim():
    s = MergeSimulation(SCENARIO)
    yield s
    s.close()


def test_policy_and_trainer_name_the_same_options():
    assert HEARS == POLICY_HEARS
    assert SAVED_BEFORE["hears"] == "avs" and SAVED_BEFORE["roadside_range"] == DEFAULT_RANGE_M
    assert {"hears", "roadside_range"} <= set(PPOConfig.RESUME_KEYS)
    cfg = PPOConfig(timesteps=10, out="x")
    assert (cfg.hears, cfg.roadside_range) == ("avs", DEFAULT_RANGE_M)


@pytest.mark.parametrize("kw, says", [
    ({"hears": "roadside"}, "hears: must be one of avs, avs+roadside"),
    ({"hears": "avs+roadside", "arch": "mlp"}, "hears: avs+roadside needs --arch attention"),
    ({"hears": "avs+roadside", "scenario": "toy"}, "hears: avs+roadside needs a SUMO scenario"),
    ({"hears": "avs+roadside", "view": "global"}, "hears: avs+roadside with --view global"),
    ({"roadside_range": 0.0}, "roadside_range: must be a finite number of metres > 0"),
    ({"roadside_range": float("inf")}, "roadside_range: must be a finite number"),
])
def test_bad_settings_are_refused_by_name(kw, says):
    with pytest.raises(ConfigError, match=says.replace("+", r"\+")):
        PPOConfig(timesteps=10, out="x", **kw)


def test_a_rollout_adds_the_ramp_vehicles_as_uncontrolled_tokens(sim):
    policy = roadside_policy()
    traj = run_episode(sim, numpy_actor(policy.net), Job(0, 5, 6, roadside_range=DEFAULT_RANGE_M,
                                                         edge_dropout=0.3), (-1.5, 1.5), policy.config.input_dim)
    ends = np.cumsum(traj.counts)
    kinds, ctl = traj.obs[:, -1], traj.controlled
    assert traj.obs.shape[1] == 6 and set(np.unique(kinds)) == {AV, RAMP}
    assert np.array_equal(ctl, kinds == AV)
    assert not traj.actions[~ctl].any() and not traj.means[~ctl].any()
    # Every step's AVs first, then its ramp rows: speed alone, positions those of the unit's view.
    ramp_rows = traj.obs[kinds == RAMP]
    assert not ramp_rows[:, 1:5].any() and (ramp_rows[:, 0] >= 0).all()
    steps_with_ramp = sum(1 for s, e in zip(ends - traj.counts, ends) if (kinds[s:e] == RAMP).any())
    assert steps_with_ramp > len(traj.counts) // 3
    # Each step's AVs first, then its ramp rows; edge dropout deletes AV-AV edges only: every edge to
    # and from a ramp token is kept (the view arrives whole or not at all).
    offset = dropped = 0
    for s, e in zip(ends - traj.counts, ends):
        n, ramp = e - s, kinds[s:e] == RAMP
        assert (np.diff(kinds[s:e]) >= 0).all()
        keep = traj.edges[offset:offset + n * n].reshape(n, n)
        offset += n * n
        assert keep[ramp].all() and keep[:, ramp].all()
        dropped += int((~keep[~ramp][:, ~ramp]).sum())
    assert offset == len(traj.edges) and dropped > 0  # the AVs' edges are dropped


def test_a_vehicles_own_decision_reads_what_the_batched_forward_reads(sim):
    """The fleet's per-vehicle path (VehicleController with the step's roadside rows, what a slot's
    controller runs) gives each AV the action of its row in the batched forward over the step's
    tokens (what rollouts and `avfleet eval --batched` run), on real SUMO, step after step."""
    from training.rollout import _tokens

    policy = roadside_policy()
    actor = torch_actor(policy.net)
    sim.reset(7)
    unit = RoadsideUnit(sim.net, DEFAULT_RANGE_M)
    steps_with_ramp = 0
    for step in range(100):
        obs = sim.observations()
        rows, pos, ids = _tokens(sim, unit, obs, policy.config.input_dim)
        ramp = ramp_features(unit.rows(sim))
        steps_with_ramp += bool(len(ramp[0])) and bool(ids)
        actions = {}
        if ids:
            mean, _, ctl = actor(rows, pos, None)
            assert ctl.tolist() == [True] * len(ids) + [False] * len(ramp[0])
            heard = [Heard(v, np.asarray(obs[v].features, np.float32), float(obs[v].position)) for v in ids]
            for k, own in enumerate(heard):
                decision = VehicleController(policy, CommConfig(), own.vehicle_id, 0).decide(step, own, heard, ramp)
                assert decision.accel == pytest.approx(float(np.clip(mean[k], -1.5, 1.5)), abs=1e-5)
                actions[own.vehicle_id] = decision.accel
        sim.step(actions)
    assert steps_with_ramp > 30


def test_a_short_training_runs_and_its_policy_evaluates_both_ways(tmp_path):
    out = tmp_path / "run"
    r = avfleet({}, "train", "--scenario", "merge2", "--hears", "avs+roadside", "--roadside-range", "150",
                "--timesteps", "3000", "--episodes-per-iter", "2", "--workers", "1", "--horizon", "300",
                "--no-compile", "--no-progress", "--out", str(out), timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    config = json.loads((out / "config.json").read_text())
    assert config["hears"] == "avs+roadside" and config["policy"]["hears"] == "avs+roadside"
    meta = json.loads((out / "policy" / "policy.json").read_text())
    assert meta["architecture"]["hears"] == "avs+roadside"
    assert meta["training"]["hyperparameters"]["roadside_range"] == 150.0
    results = []
    for mode in ([], ["--batched"]):
        path = tmp_path / f"eval{len(results)}.json"
        r = avfleet({}, "eval", "--scenario", "merge2", "--set", "ramp_inflow=600", "--policy", str(out / "policy"),
                    "--horizon", "100", "--seed", "4", "--no-progress", "--json", str(path), *mode)
        assert r.returncode == 0, r.stderr[-3000:]
        results.append(json.loads(path.read_text()))
    dec, bat = results
    assert (dec["evaluation"], bat["evaluation"]) == ("decentralised", "batched")
    assert dec["roadside_range"] == bat["roadside_range"] == 150.0  # the range it trained with
    assert dec["mean_speed"] == pytest.approx(bat["mean_speed"], rel=0.01)


def test_the_update_reads_the_rollouts_tokens_compiled_and_eager_alike(sim):
    """The trainer's padded batch of a roadside rollout gives back the Gaussians the numpy rollout
    recorded (ratio 1 on every AV, the ramp rows and padding uncontrolled), and the compiled policy
    loss equals the eager one on it."""
    from fleet_policy import distributions as D
    from training import objective
    from training.batch import make_batch

    policy = roadside_policy(seed=8)
    traj = run_episode(sim, numpy_actor(policy.net), Job(0, 9, 10, roadside_range=DEFAULT_RANGE_M), (-1.5, 1.5),
                       policy.config.input_dim)
    b = make_batch([traj])
    b.add_graphs(policy.net)
    mb = b.minibatch(torch.arange(len(b)))
    assert int((mb["mask"] & ~mb["ctl"]).sum()) == int((traj.obs[:, -1] == RAMP).sum()) > 0
    with torch.no_grad():
        out = policy.net(mb["obs"], mb["pos"], mb["mask"], graph=mb["pi_graph"])
    assert torch.equal(out.controlled, mb["ctl"])
    torch.testing.assert_close(out.mean, mb["old_mean"], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(out.log_var, mb["old_lv"], rtol=1e-4, atol=1e-4)
    old_logp = D.joint_log_prob(mb["actions"], mb["old_mean"], mb["old_lv"], mb["ctl"])
    adv = torch.randn(len(b), generator=torch.Generator().manual_seed(0))
    results = []
    for f in (objective.policy_loss, torch.compile(objective.policy_loss, dynamic=False)):
        policy.net.zero_grad(set_to_none=True)
        loss, stats = f(policy.net, mb, old_logp, mb["old_mean"], mb["old_lv"], adv, torch.tensor(0.2), 0.3, 0.0,
                        "joint")
        loss.backward()
        results.append([stats] + [p.grad.clone() for p in policy.net.parameters() if p.grad is not None])
    assert abs(float(results[0][0][3])) < 1e-4  # approx_kl: the rollout's own policy
    for eager, compiled in zip(*results):
        torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-6)
