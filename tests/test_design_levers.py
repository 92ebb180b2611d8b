"""The trainer's design levers (issue 36), each an `avfleet train` option whose default is today's:
``--ratio`` (PPO's joint or per-agent ratio), ``--action-mean`` (a linear or tanh-bounded Gaussian
mean, part of the policy) and ``--feature-scale`` (the gaps normalised by the network length or to
unit range, in the policy's observation spec). Hand computations, the torch and numpy forwards,
checkpoints old and new, and a toy run that records all three."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet_launch.fleet_options import DEFAULT_POLICY
from fleet_policy import (
    ActionSpec,
    CheckpointError,
    ObservationSpec,
    Policy,
    PolicyConfig,
    build_net,
    load_checkpoint,
    read_metadata,
    save_checkpoint,
)
from fleet_policy import config as policy_config
from fleet_policy.config import ConfigError as PolicyConfigError
from fleet_policy.numpy_forward import NumpyForward
from fleet_policy.serialise import META_FILE, compute_content_hash
from merge_scenario.observation import FEATURE_NAMES, feature_row
from training import objective, ppo
from training.config import ACTION_MEANS, SAVED_BEFORE, ConfigError, PPOConfig
from training.envs import EnvSpec
from training.feature_scale import UNIT_GAP_M, feature_scales

ROOT = Path(__file__).resolve().parents[1]
PERIODIC = ROOT / "checkpoints" / "demand" / "merge2_attention_s0" / "policy"  # saved before the option


# -- --ratio ----------------------------------------------------------------------------------------
# 2 steps of 3 AVs; step 1's third AV is masked (padding), with a log-ratio that would count if it leaked.
LOGRATIO = torch.tensor([[0.1, 0.3, -0.4], [0.5, -0.1, 5.0]], dtype=torch.float64)
CTL = torch.tensor([[True, True, True], [True, True, False]])
ADV = torch.tensor([1.0, -2.0], dtype=torch.float64)
CLIP = 0.2


def test_per_agent_ratio_by_hand():
    new_lp = LOGRATIO - 1.0
    old_lp = torch.full_like(LOGRATIO, -1.0)
    loss, approx_kl, clipfrac = objective.per_agent_surrogate(new_lp, old_lp, CTL, ADV, CLIP)
    e = math.exp
    # step 0 (A = 1):  r = e^.1 = 1.105 inside the clip -> 1.105; e^.3 = 1.350 > 1.2 -> 1.2; e^-.4 = 0.670 < 0.8,
    #                  and min(0.670, 0.8) = 0.670 (a low ratio with A > 0 is not clipped)
    # step 1 (A = -2): e^.5 = 1.649 -> min(-3.297, -2.4) = -3.297; e^-.1 = 0.905 inside -> -1.810
    surrogates = [e(0.1), 1.2, e(-0.4), -2 * e(0.5), -2 * e(-0.1)]
    assert float(loss) == pytest.approx(-sum(surrogates) / 5, rel=1e-12)  # a mean over the 5 AV decisions
    assert float(clipfrac) == pytest.approx(3 / 5)  # e^.3, e^-.4 and e^.5 are beyond 1 +- 0.2
    kls = [(e(x) - 1) - x for x in (0.1, 0.3, -0.4, 0.5, -0.1)]
    assert float(approx_kl) == pytest.approx(sum(kls) / 5, rel=1e-12)
    # the masked AV counts nowhere, whatever its numbers
    other = LOGRATIO.clone()
    other[1, 2] = -40.0
    again = objective.per_agent_surrogate(other - 1.0, old_lp, CTL, ADV, CLIP)
    assert [float(x) for x in again] == [float(loss), float(approx_kl), float(clipfrac)]


def test_joint_ratio_by_hand():
    new_lp = LOGRATIO - 1.0
    old_joint = torch.tensor([-3.0, -2.0], dtype=torch.float64)  # the controlled AVs' old log-probs, summed
    loss, approx_kl, clipfrac = objective.joint_surrogate(new_lp, old_joint, CTL, ADV, CLIP)
    e = math.exp
    # step 0: log-ratio 0.1 + 0.3 - 0.4 = 0 -> r = 1 -> 1 * 1; step 1: 0.5 - 0.1 = 0.4 -> r = 1.492 > 1.2, A = -2
    # -> min(-2.984, -2.4) = -2.984. The per-agent ratio clipped three AVs of these five; the joint one clips
    # one step of two, and step 0's AVs not at all, their log-ratios cancelling in the sum.
    assert float(loss) == pytest.approx(-(1.0 - 2 * e(0.4)) / 2, rel=1e-12)
    assert float(clipfrac) == pytest.approx(1 / 2)
    assert float(approx_kl) == pytest.approx((0.0 + (e(0.4) - 1 - 0.4)) / 2, rel=1e-12)


def _batch(mask, seed=0):
    """A 2-step, 3-AV minibatch for policy_loss, its old Gaussians near the network's own."""
    torch.manual_seed(seed)
    net = build_net(PolicyConfig(), ObservationSpec(FEATURE_NAMES)).double()
    obs = torch.rand(2, 3, 5, dtype=torch.float64)
    pos = torch.tensor([[10.0, 50.0, 0.0], [30.0, 20.0, 5.0]], dtype=torch.float64)
    actions = torch.tensor([[0.3, -0.4, 0.1], [1.0, 0.2, -0.1]], dtype=torch.float64)
    with torch.no_grad():
        out0 = net(obs, pos, mask)
    old_mean = torch.where(mask, out0.mean + torch.tensor([[0.05, -0.2, 0.1], [0.3, 0.0, -0.1]]), 0)
    old_lv = torch.where(mask, out0.log_var - 0.1, 0)
    mb = {"obs": obs, "pos": pos, "mask": mask, "ctl": mask, "actions": actions, "edges": None, "pi_graph": None}
    old_logp = ppo.D.joint_log_prob(actions, old_mean, old_lv, mask)
    return net, mb, old_logp, old_mean, old_lv


def _loss(ratio, net, mb, old_logp, old_mean, old_lv):
    net.zero_grad(set_to_none=True)
    adv = torch.tensor([0.7, -1.3], dtype=torch.float64)
    loss, stats = objective.policy_loss(net, mb, old_logp, old_mean, old_lv, adv, torch.tensor(0.2), 0.1, 0.01, ratio)
    loss.backward()
    return loss.detach(), stats, [p.grad.clone() for p in net.parameters() if p.grad is not None]


def test_per_agent_policy_loss_against_torch_distributions():
    mask = torch.tensor([[True, True, False], [True, True, True]])
    net, mb, old_logp, old_mean, old_lv = _batch(mask)
    loss, stats, _ = _loss("per-agent", net, mb, old_logp, old_mean, old_lv)
    normal = lambda m, lv: torch.distributions.Normal(m, torch.exp(0.5 * lv))  # noqa: E731
    with torch.no_grad():
        out = net(mb["obs"], mb["pos"], mask)
        r = torch.exp(normal(out.mean, out.log_var).log_prob(mb["actions"])
                      - normal(old_mean, old_lv).log_prob(mb["actions"]))
    surr = [min(float(r[t, i]) * a, min(max(float(r[t, i]), 0.9), 1.1) * a)
            for t, a in enumerate((0.7, -1.3)) for i in range(3) if mask[t, i]]
    assert len(surr) == 5
    assert float(stats[0]) == pytest.approx(-sum(surr) / 5, rel=1e-9)
    clipped = [abs(float(r[t, i]) - 1) > 0.1 for t in range(2) for i in range(3) if mask[t, i]]
    assert 0 < sum(clipped) < 5  # the example clips some AVs, not all
    assert float(stats[4]) == pytest.approx(sum(clipped) / 5)
    # entropy and KL as under the joint ratio
    joint = _loss("joint", net, mb, old_logp, old_mean, old_lv)[1]
    assert float(stats[1]) == float(joint[1]) and float(stats[2]) == float(joint[2])
    assert float(loss) == pytest.approx(float(stats[0]) - 0.01 * float(stats[1]) + 0.2 * float(stats[2]), rel=1e-9)


def test_per_agent_equals_joint_with_one_av_controlled():
    mask = torch.tensor([[False, True, False], [True, False, False]])  # one AV per step
    args = _batch(mask, seed=1)
    loss_j, stats_j, grads_j = _loss("joint", *args)
    loss_p, stats_p, grads_p = _loss("per-agent", *args)
    torch.testing.assert_close(loss_p, loss_j)
    torch.testing.assert_close(stats_p, stats_j)
    assert len(grads_j) == len(grads_p) > 1
    for a, b in zip(grads_j, grads_p):
        torch.testing.assert_close(a, b)


def test_per_agent_ignores_masked_avs():
    mask = torch.tensor([[True, True, False], [True, True, False]])
    net, mb, old_logp, old_mean, old_lv = _batch(mask, seed=2)
    loss, stats, grads = _loss("per-agent", net, mb, old_logp, old_mean, old_lv)
    mb["actions"][:, 2] = torch.tensor([7.0, -9.0], dtype=torch.float64)  # the padded AV's "actions"
    old_mean[:, 2], old_lv[:, 2] = 3.0, 2.0
    loss2, stats2, grads2 = _loss("per-agent", net, mb, old_logp, old_mean, old_lv)
    assert float(loss2) == float(loss) and torch.equal(stats2, stats)
    assert all(torch.equal(a, b) for a, b in zip(grads, grads2))


def test_per_agent_gradient_points_where_the_joint_one_does_at_ratio_one():
    """Before the first step of an update (new = old policy) the per-agent loss's policy-gradient is the
    joint one's over the minibatch's mean AV count (steps of 2 and 3 AVs: 5 decisions over 2 steps)."""
    mask = torch.tensor([[True, True, False], [True, True, True]])
    net, mb, _, _, _ = _batch(mask, seed=3)
    with torch.no_grad():
        out = net(mb["obs"], mb["pos"], mask)
    old_mean, old_lv = out.mean.clone(), out.log_var.clone()
    old_logp = ppo.D.joint_log_prob(mb["actions"], old_mean, old_lv, mask)
    adv = torch.tensor([0.7, -1.3], dtype=torch.float64)
    grads = {}
    for ratio in ("joint", "per-agent"):
        net.zero_grad(set_to_none=True)
        objective.policy_loss(net, mb, old_logp, old_mean, old_lv, adv, torch.tensor(0.0), 0.1, 0.0, ratio)[0].backward()
        grads[ratio] = [p.grad.clone() for p in net.parameters() if p.grad is not None]
    for j, p in zip(grads["joint"], grads["per-agent"]):
        torch.testing.assert_close(p * 5 / 2, j)


def test_compiled_per_agent_loss_equals_the_eager_one():
    """policy_loss runs compiled in training; its ratio is a Python string, so each is a graph of its own."""
    torch.manual_seed(4)
    net = build_net(PolicyConfig(), ObservationSpec(FEATURE_NAMES))
    B, N = 16, 5
    mask = torch.arange(N)[None] < torch.randint(1, N + 1, (B,))[:, None]
    obs, pos = torch.rand(B, N, 5), torch.rand(B, N, dtype=torch.float64) * 100
    with torch.no_grad():
        out0 = net(obs, pos, mask)
    old_mean, old_lv = torch.where(mask, out0.mean + 0.3 * torch.randn(B, N), 0), torch.where(mask, out0.log_var - 0.1, 0)
    actions = torch.where(mask, torch.randn(B, N), 0)
    mb = {"obs": obs, "pos": pos, "mask": mask, "ctl": mask, "actions": actions, "edges": None,
          "pi_graph": net.graph(pos, mask)}
    old_logp = ppo.D.joint_log_prob(actions, old_mean, old_lv, mask)
    adv = torch.randn(B)
    results = []
    for f in (objective.policy_loss, torch.compile(objective.policy_loss, dynamic=False)):
        net.zero_grad(set_to_none=True)
        loss, stats = f(net, mb, old_logp, old_mean, old_lv, adv, torch.tensor(0.2), 0.1, 0.0, "per-agent")
        loss.backward()
        results.append([stats] + [p.grad.clone() for p in net.parameters() if p.grad is not None])
    assert 0 < float(results[0][0][4]) < 1  # some AVs clipped
    for eager, compiled in zip(*results):
        torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-6)


# -- --action-mean ----------------------------------------------------------------------------------
SPEC = ObservationSpec(("a", "b", "c", "d", "e"), shift=(0.1, 0, 0, 0, 0.2), scale=(0.5, 1, 1, 2, 1))
BOUNDS = [ActionSpec(-1.5, 1.5), ActionSpec(-3.0, 2.0)]


def loud_net(arch, action_spec, action_mean="tanh", gain=3.0, **kw):
    """A net whose raw mean output runs far beyond the bounds (weights perturbed by ``gain``)."""
    torch.manual_seed(0)
    net = build_net(PolicyConfig(arch=arch, action_mean=action_mean, **kw), SPEC, action_spec)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(gain * torch.randn_like(p))
    return net.eval()


def test_policy_and_trainer_name_the_same_action_means():
    assert ACTION_MEANS == policy_config.ACTION_MEANS


def test_tanh_mean_by_hand():
    raw = torch.tensor([0.3, 0.0, 40.0, -40.0])
    sym = build_net(PolicyConfig(action_mean="tanh"), SPEC, ActionSpec(-1.5, 1.5))
    # a_max tanh(raw / a_max): slope 1 at 0, the bounds at the ends
    torch.testing.assert_close(sym.action_mean(raw, None), torch.tensor([1.5 * math.tanh(0.2), 0.0, 1.5, -1.5]))
    # bounds [-3, 2]: centre -0.5, half-width 2.5
    asym = build_net(PolicyConfig(action_mean="tanh"), SPEC, ActionSpec(-3.0, 2.0))
    torch.testing.assert_close(asym.action_mean(torch.tensor([1.0, -0.5, 40.0, -40.0]), None),
                               torch.tensor([-0.5 + 2.5 * math.tanh(0.6), -0.5, 2.0, -3.0]))
    lin = build_net(PolicyConfig(), SPEC, ActionSpec(-1.5, 1.5))
    assert torch.equal(lin.action_mean(raw, None), raw)


@pytest.mark.parametrize("spec", BOUNDS, ids=["symmetric", "asymmetric"])
@pytest.mark.parametrize("arch,kw", [("attention", {}), ("mlp", {"num_rl": 4})])
def test_numpy_forward_matches_torch_with_tanh(spec, arch, kw):
    net = loud_net(arch, spec, **kw)
    fwd = NumpyForward(net)
    rng = np.random.default_rng(1)
    obs, pos = rng.random((7, 5)).astype(np.float32), rng.random(7) * 900
    mean, log_var, ctl = fwd(obs, pos)
    with torch.no_grad():
        out = net(torch.from_numpy(obs)[None], torch.from_numpy(pos)[None])
    np.testing.assert_allclose(mean, out.mean[0].numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(log_var, out.log_var[0].numpy(), rtol=1e-4, atol=1e-5)
    assert np.array_equal(ctl, out.controlled[0].numpy())
    assert np.abs(mean[ctl]).max() > 0.5  # the example is not all near the centre


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 12), seed=st.integers(0, 2**31 - 1), arch=st.sampled_from(["attention", "mlp"]),
       spec=st.sampled_from(BOUNDS), spread=st.floats(0.0, 100.0))
def test_tanh_mean_never_leaves_the_bounds(n, seed, arch, spec, spread):
    rng = np.random.default_rng(seed)
    obs = (rng.standard_normal((n, 5)) * spread).astype(np.float32)
    pos = rng.random(n) * 900
    nets = {m: loud_net(arch, spec, m, gain=5.0, num_rl=4) if arch == "mlp" else loud_net(arch, spec, m, gain=5.0)
            for m in ("tanh", "linear")}
    with torch.no_grad():
        torch_mean = nets["tanh"](torch.from_numpy(obs)[None], torch.from_numpy(pos)[None]).mean[0].numpy()
    for mean in (torch_mean, NumpyForward(nets["tanh"])(obs, pos)[0]):
        assert np.all((mean >= spec.low) & (mean <= spec.high)), mean


def test_linear_mean_does_leave_the_bounds():
    """What the tanh mean prevents (so the property above can fail): the same loud net, linear."""
    net = loud_net("attention", ActionSpec(-1.5, 1.5), "linear", gain=5.0)
    rng = np.random.default_rng(0)
    mean = NumpyForward(net)(rng.random((12, 5)).astype(np.float32), rng.random(12) * 900)[0]
    assert np.abs(mean).max() > 1.5


def test_a_tanh_checkpoint_round_trips(tmp_path):
    spec = ActionSpec(-3.0, 2.0)
    pol = Policy(loud_net("attention", spec), SPEC, spec, training={"scenario": "merge2", "steps": 1, "seed": 0})
    save_checkpoint(tmp_path / "ckpt", pol)
    meta = read_metadata(tmp_path / "ckpt")
    assert meta["architecture"]["action_mean"] == "tanh"
    loaded = load_checkpoint(tmp_path / "ckpt", expected_spec=SPEC, expected_action=spec)
    assert loaded.config.action_mean == "tanh" and loaded.policy_hash == pol.policy_hash
    rng = np.random.default_rng(2)
    obs, pos = rng.random((9, 5)).astype(np.float32), rng.random(9) * 900
    assert np.array_equal(loaded.act(obs, pos).accel, pol.act(obs, pos).accel)
    # act_one: the numpy forward a controller node runs, from the loaded weights' bounds
    one = [loaded.act_one(obs[k], pos[k], np.delete(obs, k, 0), np.delete(pos, k)) for k in range(9)]
    np.testing.assert_allclose(one, pol.act(obs, pos).accel, rtol=1e-4, atol=1e-5)
    # bounds in the metadata that the weights do not hold are refused
    meta["action"]["high"] = 1.5
    meta["content_hash"] = compute_content_hash(meta)
    (tmp_path / "ckpt" / META_FILE).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="action bounds in the weights"):
        load_checkpoint(tmp_path / "ckpt")


def test_a_checkpoint_saved_before_the_option_loads_as_linear_with_its_hash():
    meta = read_metadata(PERIODIC)
    assert "action_mean" not in meta["architecture"]
    pol = load_checkpoint(PERIODIC)  # checks its recorded content hash is reproduced
    assert pol.config.action_mean == "linear"
    assert pol.content_hash == meta["content_hash"] and pol.policy_hash == "ba3cd5c5c7d911e3"
    assert "action_low" not in pol.net.state_dict()


def test_the_bundled_default_is_the_residual_on_idm_trained_on_random_traffic():
    """checkpoints/merge2_attention is the ablation's `mean_idm` run, the one every default-facing
    figure in the docs was measured with (its hash is in them)."""
    meta = read_metadata(DEFAULT_POLICY)
    pol = load_checkpoint(DEFAULT_POLICY)
    assert pol.config.action_mean == "idm" and pol.policy_hash == "da7ce6c9a9974515"
    assert meta["training"]["scenario"] == "merge2-random" and meta["training"]["steps"] == 2_400_000
    assert (ROOT / "studies/ablation/logs/mean_idm_s0/policy/weights.safetensors").read_bytes() == (
        DEFAULT_POLICY / "weights.safetensors").read_bytes()


def test_policy_config_reads_action_mean_as_optional():
    d = PolicyConfig().to_dict()
    assert "action_mean" not in d and PolicyConfig.from_dict(d).action_mean == "linear"
    tanh = PolicyConfig(arch="mlp", action_mean="tanh")
    assert PolicyConfig.from_dict(tanh.to_dict()) == tanh
    with pytest.raises(PolicyConfigError, match="action_mean must be one of"):
        PolicyConfig.from_dict({**d, "action_mean": "sigmoid"})


# -- --action-mean idm: a residual on the bounded IDM ----------------------------------------------------
MERGE2 = EnvSpec("merge2")


def idm_policy(silent: bool, seed: int = 0) -> Policy:
    """An attention policy with the 'idm' mean, its base filled from merge2; ``silent``: its head's mean
    output is 0 (a fresh policy's is near it), so that its mean is the base alone."""
    pol = Policy.create(PolicyConfig(action_mean="idm"), ObservationSpec(FEATURE_NAMES), ActionSpec(-1.5, 1.5), seed=seed)
    pol.net.set_idm_base(**MERGE2.idm_base())
    with torch.no_grad():
        if silent:
            pol.net.pi_head.weight[0].zero_()
            pol.net.pi_head.bias[0].zero_()
        else:
            pol.net.pi_head.weight[0].normal_(0.0, 0.5)
    return pol


def road_features(rng, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n AVs' features as the scenario computes them (speeds, leaders, gaps of a real road), and positions."""
    L = MERGE2.feature_length()
    rows = [feature_row(v, None if k == 0 else float(rng.uniform(0, 30)), None if k == 0 else float(rng.uniform(1, 150)),
                        None, None, L) for k, v in enumerate(rng.uniform(0, 30, n))]
    return np.asarray(rows, np.float32), np.sort(rng.random(n) * 900)


def test_a_silent_idm_policy_drives_as_the_bounded_idm():
    from fleet_control.classical import RuleController, parse_spec, road_for

    pol = idm_policy(silent=True)
    rule = RuleController(parse_spec("bounded-idm"), road_for(MERGE2.config()))
    obs, pos = road_features(np.random.default_rng(4), 12)
    want = np.array([rule.vehicle().act(f) for f in obs])
    assert np.abs(want).max() == 1.5 and (np.abs(want) < 1.5).any()  # some clipped, some not
    np.testing.assert_allclose(pol.act(obs, pos).accel, want, atol=1e-4)  # torch, batched
    np.testing.assert_allclose(NumpyForward(pol.net)(obs, pos)[0], want, atol=1e-4)
    one = [pol.act_one(obs[k], pos[k], np.delete(obs, k, 0), np.delete(pos, k)) for k in range(12)]
    np.testing.assert_allclose(one, want, atol=1e-4)  # the numpy forward of a controller node


def test_the_idm_mean_is_the_base_plus_the_network():
    pol = idm_policy(silent=False)
    lin = Policy.create(PolicyConfig(), ObservationSpec(FEATURE_NAMES), ActionSpec(-1.5, 1.5))
    lin.net.load_state_dict({k: v for k, v in pol.net.state_dict().items() if k != "idm_base"})
    silent = idm_policy(silent=True)
    obs, pos = road_features(np.random.default_rng(5), 9)
    x, p = torch.from_numpy(obs)[None], torch.from_numpy(pos)[None]
    with torch.no_grad():
        residual = pol.net(x, p).mean - silent.net(x, p).mean
        torch.testing.assert_close(residual, lin.net(x, p).mean, rtol=1e-5, atol=1e-5)
        assert residual.abs().max() > 0.1  # the network moves it
        np.testing.assert_allclose(NumpyForward(pol.net)(obs, pos)[0], pol.net(x, p).mean[0].numpy(), atol=1e-4)


def test_an_idm_checkpoint_round_trips_and_an_unfilled_one_is_refused(tmp_path):
    pol = idm_policy(silent=False)
    pol.training = {"scenario": "merge2", "steps": 1, "seed": 0}
    save_checkpoint(tmp_path / "ckpt", pol)
    loaded = load_checkpoint(tmp_path / "ckpt", expected_spec=FEATURE_NAMES, expected_action=ActionSpec(-1.5, 1.5))
    assert loaded.config.action_mean == "idm" and loaded.policy_hash == pol.policy_hash
    torch.testing.assert_close(loaded.net.idm_base, pol.net.idm_base)
    obs, pos = road_features(np.random.default_rng(6), 7)
    assert np.array_equal(loaded.act(obs, pos).accel, pol.act(obs, pos).accel)
    unfilled = Policy.create(PolicyConfig(action_mean="idm"), ObservationSpec(FEATURE_NAMES), seed=0)
    with pytest.raises(CheckpointError, match="tensor idm_base holds non-finite values; not saved"):
        save_checkpoint(tmp_path / "unfilled", unfilled)
    assert not (tmp_path / "unfilled").exists()
    with pytest.raises(ValueError, match="set_idm_base takes"):
        unfilled.net.set_idm_base(v0=30.0)


def test_the_idm_mean_needs_attention_and_the_features_it_reads():
    with pytest.raises(PolicyConfigError, match="action_mean 'idm' needs arch 'attention'"):
        PolicyConfig(arch="mlp", action_mean="idm")
    with pytest.raises(PolicyConfigError, match="the observation lacks lead_gap"):
        build_net(PolicyConfig(action_mean="idm"), SPEC.__class__(("speed", "lead_speed_diff", "x", "y", "z")))


def test_a_toy_run_with_the_idm_mean_fills_its_base_and_resumes(tmp_path):
    cfg = dict(scenario="toy", arch="attention", timesteps=240, seed=3, workers=0, episodes_per_iter=4,
               minibatch_steps=64, update_epochs=2, progress=False, threads=1, action_mean="idm")
    out = tmp_path / "run"
    ppo.train(PPOConfig(out=str(out), **cfg))
    pol = load_checkpoint(out / "policy")
    assert pol.config.action_mean == "idm" and pol.training["hyperparameters"]["action_mean"] == "idm"
    base = dict(zip(("v0", "T", "s0", "a", "b", "delta", "speed_scale", "gap_scale", "low", "high"),
                    pol.net.idm_base.tolist()))
    assert base == pytest.approx(EnvSpec("toy").idm_base()) and base["gap_scale"] == 400.0  # the toy road
    res = ppo.train(PPOConfig(out=str(out), resume=True, **{**cfg, "timesteps": 480}))
    assert res["iterations"] == 2
    with pytest.raises(ppo.TrainingError, match="action_mean was 'idm', now 'linear'"):
        ppo.train(PPOConfig(out=str(out), resume=True, **{**cfg, "timesteps": 720, "action_mean": "linear"}))


# -- --feature-scale --------------------------------------------------------------------------------
def test_network_scale_keeps_todays_spec():
    scales = feature_scales(FEATURE_NAMES, "network", EnvSpec("merge2"))
    assert ObservationSpec(FEATURE_NAMES, scale=scales) == ObservationSpec(FEATURE_NAMES)


@pytest.mark.parametrize("scenario,length", [("merge2", 947.68), ("toy", 400.0)])
def test_unit_scale_reads_a_100_m_gap_as_one(scenario, length):
    env = EnvSpec(scenario)
    L = env.feature_length()
    assert L == pytest.approx(length, abs=0.01)
    spec = ObservationSpec(FEATURE_NAMES, scale=feature_scales(FEATURE_NAMES, "unit", env))
    net = build_net(PolicyConfig(), spec)
    # the features on the wire, as the scenario computes them: 100 m and 25 m gaps, over L
    wire = torch.tensor([[feature_row(12.0, 15.0, 100.0, 9.0, 25.0, L)]], dtype=torch.float32)
    assert float(wire[0, 0, 2]) == pytest.approx(100.0 / L, rel=1e-6)
    x = net.normalise(wire)[0, 0]
    assert float(x[2]) == pytest.approx(1.0, rel=1e-6) and float(x[4]) == pytest.approx(25.0 / UNIT_GAP_M, rel=1e-6)
    torch.testing.assert_close(x[[0, 1, 3]], wire[0, 0, [0, 1, 3]])  # the speeds as they come


# -- the options ------------------------------------------------------------------------------------
@pytest.mark.parametrize("field,bad", [("ratio", "each"), ("action_mean", "sigmoid"), ("feature_scale", "metres")])
def test_a_bad_value_is_refused_naming_its_option(field, bad):
    with pytest.raises(ConfigError) as e:
        PPOConfig(scenario="toy", timesteps=10, out="x", **{field: bad})
    assert e.value.field == field and repr(bad) in str(e.value)


def test_defaults_are_what_a_run_saved_before_them_trained_with():
    cfg = PPOConfig(scenario="toy", timesteps=10, out="x")
    for field in ("ratio", "action_mean", "feature_scale"):
        assert SAVED_BEFORE[field] == getattr(cfg, field)
        assert field in PPOConfig.RESUME_KEYS


def test_a_toy_run_records_its_levers_and_resumes_only_with_them(tmp_path):
    levers = dict(ratio="per-agent", action_mean="tanh", feature_scale="unit")
    cfg = dict(scenario="toy", arch="attention", timesteps=240, seed=3, workers=0, episodes_per_iter=4,
               minibatch_steps=64, update_epochs=2, progress=False, threads=1)
    out = tmp_path / "run"
    res = ppo.train(PPOConfig(out=str(out), **cfg, **levers))
    assert res["iterations"] == 1
    saved = json.loads((out / "config.json").read_text())
    assert {k: saved[k] for k in levers} == levers and saved["policy"]["action_mean"] == "tanh"
    pol = load_checkpoint(out / "policy")
    assert pol.config.action_mean == "tanh"
    assert {k: pol.training["hyperparameters"][k] for k in levers} == levers
    gap = UNIT_GAP_M / 400.0  # the toy road's length
    assert pol.obs_spec.scale == (1.0, 1.0, gap, 1.0, gap)
    with pytest.raises(ppo.TrainingError, match="ratio was 'per-agent', now 'joint'"):
        ppo.train(PPOConfig(out=str(out), resume=True, **cfg, **{**levers, "ratio": "joint"}))
    # a warm start from it into another normalisation is refused (its normalisation comes with the weights)
    with pytest.raises(ppo.TrainingError, match="observation normalisation"):
        ppo.train(PPOConfig(out=str(tmp_path / "child"), init_from=str(out / "policy"), **cfg,
                            **{**levers, "feature_scale": "network"}))
