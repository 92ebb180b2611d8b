"""A policy that hears the roadside unit (PolicyConfig hears='avs+roadside'): the ramp's vehicles are
tokens of the attention, present but never controlled; under 'avs' (the paper's configuration) they
are not heard. The bundled checkpoint loads and acts as it did before the option existed."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from fleet_policy import ConfigError, ObservationSpec, Policy, PolicyConfig, load_checkpoint, save_checkpoint
from fleet_policy import distributions as D
from fleet_policy.numpy_forward import NumpyForward
from fleet_policy.tokens import AV, RAMP, av_rows, token_rows
from merge_scenario.observation import FEATURE_NAMES
from merge_scenario.roadside import RampVehicle, ramp_features

SPEC = ObservationSpec(FEATURE_NAMES, scale=(1, 1, 0.1, 1, 0.1))
ROADSIDE = PolicyConfig(hears="avs+roadside")
# An AV with neighbours ahead and behind (the controllers' probe context), and one ramp car.
AVS = np.array([[0.4, 0.0, 0.05, 0.0, 0.05], [0.3, 0.1, 0.02, -0.1, 0.1], [0.5, -0.2, 0.5, 0.2, 0.01],
                [0.0, 1.0, 1.0, 0.0, 1.0]], np.float32)
AV_POS = np.array([400.0, 380.0, 450.0, 900.0])
RAMP_CAR = RampVehicle("ramp_0", 1, 420.0, 12.0, 25.0)


def noisy(config: PolicyConfig, seed: int = 0) -> Policy:
    """A policy whose weights are far from the initial ones (the head starts near 0: every mean ~0)."""
    policy = Policy.create(config, SPEC, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.net.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=gen))
    return policy


def test_the_default_is_the_papers_and_its_metadata_has_no_hears():
    assert PolicyConfig().hears == "avs" and PolicyConfig().input_dim == 5
    assert "hears" not in PolicyConfig().to_dict()
    assert ROADSIDE.input_dim == 6 and ROADSIDE.to_dict()["hears"] == "avs+roadside"
    assert PolicyConfig.from_dict(ROADSIDE.to_dict()) == ROADSIDE
    assert PolicyConfig.from_dict(PolicyConfig().to_dict()) == PolicyConfig()


@pytest.mark.parametrize("kw, says", [({"hears": "ramp"}, "hears must be one of"),
                                      ({"hears": "avs+roadside", "arch": "mlp"}, "needs arch 'attention'"),
                                      ({"hears": "avs+roadside", "view": "global"}, "local view's")])
def test_bad_hears_is_refused_by_name(kw, says):
    with pytest.raises(ConfigError, match=says):
        PolicyConfig(**kw)


def test_token_rows_by_hand():
    feats, pos = ramp_features([RAMP_CAR])
    assert feats.tolist() == [[pytest.approx(12.0 / 30), 0.0, 0.0, 0.0, 0.0]] and pos.tolist() == [420.0]
    rows, rpos = token_rows(ROADSIDE, AVS[:2], AV_POS[:2], feats, pos)
    assert rows.shape == (3, 6) and rows[:, -1].tolist() == [AV, AV, RAMP]
    assert np.array_equal(rows[:2, :5], AVS[:2]) and rpos.tolist() == [400.0, 380.0, 420.0]
    assert av_rows(ROADSIDE, rows).tolist() == [True, True, False]
    # The paper's configuration hears the AVs only: the ramp rows are left out, the features as they come.
    rows, rpos = token_rows(PolicyConfig(), AVS[:2], AV_POS[:2], feats, pos)
    assert np.array_equal(rows, AVS[:2]) and rpos.tolist() == [400.0, 380.0]
    with pytest.raises(ValueError, match="1 ramp rows but 2 positions"):
        token_rows(ROADSIDE, AVS, AV_POS, feats, [1.0, 2.0])


@pytest.mark.parametrize("hears", ["avs", "avs+roadside"])
def test_a_ramp_car_changes_the_action_only_when_the_policy_hears_the_roadside(hears):
    policy = noisy(PolicyConfig(hears=hears))
    feats, pos = ramp_features([RAMP_CAR])
    alone = policy.act_one(AVS[0], AV_POS[0], AVS[1:], AV_POS[1:])
    with_ramp = policy.act_one(AVS[0], AV_POS[0], AVS[1:], AV_POS[1:], feats, pos)
    sampled = [policy.act_one(AVS[0], AV_POS[0], AVS[1:], AV_POS[1:], *r, deterministic=False,
                              generator=torch.Generator().manual_seed(5)) for r in [(None, None), (feats, pos)]]
    if hears == "avs":
        assert with_ramp == alone and sampled[0] == sampled[1]
    else:
        assert abs(with_ramp - alone) > 1e-4 and sampled[0] != sampled[1]


def test_ramp_tokens_get_no_action_and_no_log_prob_term():
    policy = noisy(ROADSIDE)
    feats, pos = ramp_features([RAMP_CAR, RampVehicle("ramp_1", 1, 470.0, 5.0, 75.0)])
    rows, rpos = token_rows(ROADSIDE, AVS, AV_POS, feats, pos)
    out = policy.net(torch.from_numpy(rows)[None], torch.from_numpy(rpos)[None])
    assert out.controlled[0].tolist() == [True] * 4 + [False] * 2
    assert out.mean[0, 4:].tolist() == [0.0, 0.0] and out.log_var[0, 4:].tolist() == [0.0, 0.0]
    acts = policy.act(rows, rpos)
    assert acts.controlled.tolist() == [True] * 4 + [False] * 2 and acts.accel[4:].tolist() == [0.0, 0.0]
    # Whatever a ramp row's "action", the joint log-probability (PPO's, over the controlled rows) is the AVs'.
    actions = torch.tensor([[0.1, -0.2, 0.3, 0.0, 5.0, -7.0]])
    other = actions.clone()
    other[0, 4:] = torch.tensor([-3.0, 2.0])
    lp = D.joint_log_prob(actions, out.mean, out.log_var, out.controlled)
    assert lp == D.joint_log_prob(other, out.mean, out.log_var, out.controlled)
    avs_only = D.log_prob(actions[:, :4], out.mean[:, :4], out.log_var[:, :4]).sum()
    assert lp.item() == pytest.approx(avs_only.item(), rel=1e-6)


@pytest.mark.parametrize("n_av, n_ramp", [(1, 0), (1, 2), (4, 1), (9, 5)])
@pytest.mark.parametrize("dropout", [False, True])
def test_numpy_forward_matches_torch_with_ramp_tokens(n_av, n_ramp, dropout):
    policy = noisy(ROADSIDE, seed=n_av + n_ramp)
    rng = np.random.default_rng(n_av * 10 + n_ramp)
    ramp = [RampVehicle(f"r{i}", 1, float(rng.uniform(300, 600)), float(rng.uniform(0, 25)), 10.0)
            for i in range(n_ramp)]
    rows, pos = token_rows(ROADSIDE, rng.random((n_av, 5)), rng.uniform(0, 900, n_av), *ramp_features(ramp))
    n = len(rows)
    keep = (rng.random((n, n)) > 0.4) if dropout else None
    mean, log_var, ctl = NumpyForward(policy.net)(rows, pos, keep)
    with torch.no_grad():
        out = policy.net(torch.from_numpy(rows)[None], torch.from_numpy(pos)[None], None,
                         None if keep is None else torch.from_numpy(keep)[None])
    assert ctl.tolist() == out.controlled[0].tolist() == [True] * n_av + [False] * n_ramp
    np.testing.assert_allclose(mean, out.mean[0].numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(log_var, out.log_var[0].numpy(), rtol=1e-4, atol=1e-5)
    # One vehicle's call (its row alone, what a controller runs) is row 0 of the batched call.
    single = policy.act_one(rows[0, :5], pos[0], rows[1:n_av, :5], pos[1:n_av], rows[n_av:, :5], pos[n_av:])
    assert single == pytest.approx(float(np.clip(out.mean[0, 0], -1.5, 1.5)), abs=1e-5)


def test_the_ramp_tokens_are_a_set():
    policy = noisy(ROADSIDE)
    ramp = [RAMP_CAR, RampVehicle("ramp_1", 1, 470.0, 5.0, 75.0), RampVehicle("ramp_2", 1, 395.0, 9.0, 0.0)]
    acts = [policy.act_one(AVS[0], AV_POS[0], AVS[1:], AV_POS[1:], *ramp_features(r)) for r in (ramp, ramp[::-1])]
    assert acts[0] == pytest.approx(acts[1], abs=1e-6)


def test_a_roadside_checkpoint_round_trips(tmp_path):
    policy = noisy(ROADSIDE)
    save_checkpoint(tmp_path / "p", policy, training={"scenario": "merge2", "steps": 0, "seed": 0})
    meta = json.loads((tmp_path / "p" / "policy.json").read_text())
    assert meta["architecture"]["hears"] == "avs+roadside"
    loaded = load_checkpoint(tmp_path / "p", expected_spec=FEATURE_NAMES)
    assert loaded.config == ROADSIDE and loaded.content_hash == meta["content_hash"]
    args = (AVS[0], AV_POS[0], AVS[1:], AV_POS[1:], *ramp_features([RAMP_CAR]))
    assert loaded.act_one(*args) == policy.act_one(*args)


def test_a_checkpoint_saved_before_the_option_loads_with_its_hash_and_acts_as_before():
    meta = json.loads(open("checkpoints/demand/merge2_attention_s0/policy/policy.json").read())
    policy = load_checkpoint("checkpoints/demand/merge2_attention_s0/policy", expected_spec=FEATURE_NAMES)
    assert policy.config.hears == "avs" and "hears" not in meta["architecture"]
    assert policy.content_hash == meta["content_hash"] == (
        "ba3cd5c5c7d911e3b53cd30b04d17a4178707c39fb47f3cd373ddf28f72b5815")
    # Computed with the code before the option existed (commit 0cb06f1), on the controllers' probe context.
    assert policy.act_one(AVS[0], AV_POS[0], AVS[1:], AV_POS[1:]) == -1.1607449054718018
    assert policy.act(AVS, AV_POS).accel.tolist() == [-1.1607446670532227, 1.5, 1.5, 1.5]
    # A ramp car is not heard by it.
    assert policy.act_one(AVS[0], AV_POS[0], AVS[1:], AV_POS[1:], *ramp_features([RAMP_CAR])) == -1.1607449054718018
