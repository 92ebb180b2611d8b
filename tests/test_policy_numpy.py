"""The numpy forward pass used by rollout workers agrees with the torch network."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fleet_policy import ObservationSpec, PolicyConfig, build_net
from fleet_policy.numpy_forward import NumpyForward

SPEC = ObservationSpec(("a", "b", "c", "d", "e"), shift=(0.1, 0, 0, 0, 0.2), scale=(0.5, 1, 1, 2, 1))


def noisy_net(arch, **kw):
    torch.manual_seed(0)
    net = build_net(PolicyConfig(arch=arch, **kw), SPEC)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.2 * torch.randn_like(p))
    return net.eval()


@pytest.mark.parametrize("arch,kw", [("attention", {}), ("attention", {"max_rel_pos": 1, "num_heads": 2}),
                                     ("attention", {"max_rel_pos": 0}), ("mlp", {"num_rl": 4})])
@pytest.mark.parametrize("n", [0, 1, 3, 12])
@pytest.mark.parametrize("dropout", [False, True])
def test_numpy_forward_matches_torch(arch, kw, n, dropout):
    net = noisy_net(arch, **kw)
    fwd = NumpyForward(net)
    rng = np.random.default_rng(n)
    obs = rng.random((n, 5)).astype(np.float32)
    pos = rng.random(n) * 900
    keep = (rng.random((n, n)) > 0.4) if dropout else None
    mean, log_var, ctl = fwd(obs, pos, keep)
    with torch.no_grad():
        out = net(torch.from_numpy(obs)[None], torch.from_numpy(pos)[None], None,
                  None if keep is None else torch.from_numpy(keep)[None])
    assert mean.shape == log_var.shape == ctl.shape == (n,)
    assert np.array_equal(ctl, out.controlled[0].numpy())
    np.testing.assert_allclose(mean, out.mean[0].numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(log_var, out.log_var[0].numpy(), rtol=1e-4, atol=1e-5)


def test_value_normalisation_keeps_the_value():
    net = noisy_net("attention")
    obs, pos = torch.rand(3, 6, 5), torch.rand(3, 6) * 900
    with torch.no_grad():
        before = net.value(obs, pos)
        net.set_value_normalisation(40.0, 7.5)
        after = net.value(obs, pos)
        raw = net.value(obs, pos, normalised=True)
    torch.testing.assert_close(after, before, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(raw * 7.5 + 40.0, after)
    assert float(net.value_shift) == 40.0 and float(net.value_scale) == 7.5


@pytest.mark.parametrize("write", ["optimiser", "load_state_dict"])
def test_act_one_and_hash_follow_weights_written_in_place(write):
    """Policy caches its numpy snapshot and content hash; a weight update must invalidate both."""
    from fleet_policy import Policy

    policy = Policy(noisy_net("attention"), SPEC)
    obs, pos = np.full(5, 0.3, np.float32), 100.0
    nb, nb_pos = np.full((2, 5), 0.6, np.float32), np.array([80.0, 140.0])
    accel, h = policy.act_one(obs, pos, nb, nb_pos), policy.policy_hash
    if write == "optimiser":
        opt = torch.optim.SGD(policy.net.parameters(), lr=0.5)
        policy.net(torch.from_numpy(nb)[None], torch.from_numpy(nb_pos)[None]).mean.sum().backward()
        opt.step()
    else:
        policy.net.load_state_dict({k: v + 0.3 if v.is_floating_point() else v
                                    for k, v in policy.net.state_dict().items()})
    assert policy.policy_hash != h
    assert policy.act_one(obs, pos, nb, nb_pos) != accel
    assert policy.act_one(obs, pos, nb, nb_pos) == Policy(policy.net, SPEC).act_one(obs, pos, nb, nb_pos)
