"""The attention policy, its value function and the MLP baseline, on real torch."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fleet_policy import ObservationSpec, Policy, PolicyConfig, build_net, edge_classes
from fleet_policy import distributions as D

NAMES = ("v", "dv_lead", "gap_lead", "dv_follow", "gap_follow")
SPEC = ObservationSpec(NAMES)


def make_net(arch="attention", seed=0, **kw):
    torch.manual_seed(seed)
    net = build_net(PolicyConfig(arch=arch, **kw), SPEC).double()
    # Non-trivial heads so that equalities are not met by near-constant outputs.
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return net.eval()


def make_set(n, seed=0, batch=None):
    g = torch.Generator().manual_seed(seed)
    shape = (n,) if batch is None else (batch, n)
    obs = torch.rand(*shape, 5, generator=g, dtype=torch.float64)
    pos = torch.rand(*shape, generator=g, dtype=torch.float64) * 900.0
    return obs, pos


ARCHS = ["attention", "mlp"]


# -- architecture ------------------------------------------------------------------------------
def test_attention_architecture_shapes():
    net = build_net(PolicyConfig(), SPEC)
    shapes = {k: tuple(v.shape) for k, v in net.named_parameters()}
    for trunk in ("pi", "vf"):
        for w in ("w_q", "w_k", "w_v"):
            assert shapes[f"{trunk}.attn.{w}.weight"] == (64, 5)  # 4 heads x 16, no bias
            assert f"{trunk}.attn.{w}.bias" not in shapes
        assert shapes[f"{trunk}.attn.a_k"] == (7, 4, 16)  # a_K per class per head
        assert shapes[f"{trunk}.attn.a_v"] == (7, 4, 16)
        assert shapes[f"{trunk}.norm1.weight"] == (64,)
        assert shapes[f"{trunk}.fc.weight"] == (64, 64)
        assert shapes[f"{trunk}.norm2.weight"] == (64,)
    assert shapes["pi_head.weight"] == (2, 64)  # mean and log-variance
    assert shapes["vf_head.weight"] == (1, 64)
    small = build_net(PolicyConfig(num_heads=2, head_dim=8, hidden=32, max_rel_pos=1), SPEC)
    s = {k: tuple(v.shape) for k, v in small.named_parameters()}
    assert s["pi.attn.a_k"] == (3, 2, 8) and s["pi.fc.weight"] == (32, 16) and s["pi_head.weight"] == (2, 32)


def test_mlp_architecture_shapes():
    net = build_net(PolicyConfig(arch="mlp", num_rl=13), SPEC)
    lin = [m for m in net.pi if isinstance(m, torch.nn.Linear)]
    assert [tuple(m.weight.shape) for m in lin] == [(64, 65), (64, 64), (26, 64)]
    assert sum(isinstance(m, torch.nn.Tanh) for m in net.pi) == 2


def test_attention_matches_hand_computation():
    """The layer is exactly e_ij = q_i.(k_j + a_K^c)/sqrt(m), z_i = sum alpha (v_j + a_V^c), no residual."""
    net = make_net(max_rel_pos=1, num_heads=2, head_dim=3, hidden=4)
    obs, pos = make_set(4, seed=3)
    cls = edge_classes(pos, 1)
    att = net.pi.attn
    x = net.normalise(obs)
    H, m = 2, 3
    Wq, Wk, Wv = att.w_q.weight.T, att.w_k.weight.T, att.w_v.weight.T
    z = torch.zeros(4, H * m, dtype=torch.float64)
    for h in range(H):
        sl = slice(h * m, (h + 1) * m)
        for i in range(4):
            e = torch.stack([
                (x[i] @ Wq[:, sl]) @ (x[j] @ Wk[:, sl] + att.a_k[cls[i, j], h]) / math.sqrt(m) for j in range(4)
            ])
            a = torch.softmax(e, 0)
            z[i, sl] = sum(a[j] * (x[j] @ Wv[:, sl] + att.a_v[cls[i, j], h]) for j in range(4))
    ln = torch.nn.functional.layer_norm
    t = net.pi
    hid = ln(torch.relu(z), (6,), t.norm1.weight, t.norm1.bias)
    hid = ln(torch.relu(hid @ t.fc.weight.T + t.fc.bias), (4,), t.norm2.weight, t.norm2.bias)
    head = hid @ net.pi_head.weight.T + net.pi_head.bias
    out = net(obs[None], pos[None])
    torch.testing.assert_close(out.mean[0], head[:, 0], rtol=0, atol=1e-12)
    torch.testing.assert_close(out.log_var[0], head[:, 1].clamp(D.LOG_VAR_MIN, D.LOG_VAR_MAX), rtol=0, atol=1e-12)


# -- edge classes ------------------------------------------------------------------------------
# Positions (m to the exit) of 6 AVs listed out of order; road order (ahead first) is
# index 4 (50 m), 1 (100), 3 (180), 0 (200), 5 (400), 2 (600): ranks 3, 1, 5, 2, 0, 4.
POS = torch.tensor([200.0, 100.0, 600.0, 180.0, 50.0, 400.0])
RANK = torch.tensor([3, 1, 5, 2, 0, 4])


def test_edge_classes_k3_worked_example():
    c = edge_classes(POS, 3)
    assert c.shape == (6, 6) and c.dtype == torch.long
    assert torch.all(torch.diagonal(c) == 3)  # self is offset 0
    # From AV 4 (front, rank 0): others are behind by 3, 1, 5, 2, 4 ranks -> clipped to 3.
    assert c[4].tolist() == [6, 4, 6, 5, 3, 6]
    # From AV 2 (last, rank 5): AV 4 is 5 ahead (clipped to -3 -> 0), AV 5 is 1 ahead (-1 -> 2).
    assert c[2].tolist() == [1, 0, 3, 0, 0, 2]
    off = (RANK[None, :] - RANK[:, None]).clamp(-3, 3) + 3
    assert torch.equal(c, off)


def test_edge_classes_k1_and_k0():
    c1 = edge_classes(POS, 1)
    assert c1[4].tolist() == [2, 2, 2, 2, 1, 2]
    assert c1[2].tolist() == [0, 0, 1, 0, 0, 0]
    assert c1[0].tolist() == [1, 0, 2, 0, 0, 2]  # AV 0 is rank 3: 1 and 3 ahead, 2 and 5 behind
    assert set(c1.unique().tolist()) == {0, 1, 2}
    c0 = edge_classes(POS, 0)
    assert torch.all(c0 == 0)  # C = 1: every edge the same class


def test_edge_classes_ranks_within_own_context():
    """With deleted edges the offset counts only the neighbours the query still attends to."""
    edges = torch.ones(6, 6, dtype=torch.bool)
    edges[2, 5] = False  # AV 2 no longer hears AV 5, which was the one just ahead of it
    c = edge_classes(POS, 3, edge_mask=edges)
    assert c[2, 0] == 2  # AV 0 (rank 3) is now 1 ahead of AV 2 in AV 2's context
    assert c[0].tolist() == edge_classes(POS, 3)[0].tolist()  # other rows unchanged
    # padded agents do not count either
    mask = torch.tensor([True, True, True, True, False, True])
    c = edge_classes(POS, 3, agent_mask=mask)
    assert c[1, 3] == 4 and c[1, 0] == 5  # AV 1 is front-most once AV 4 is padding


def test_edge_classes_ties_share_a_rank():
    c = edge_classes(torch.tensor([10.0, 10.0, 20.0]), 3)
    # both AVs at 10 m have rank 0, the one at 20 m has rank 2 (two AVs strictly ahead)
    assert c[0, 1] == 3 and c[1, 0] == 3 and c[0, 2] == 5 and c[2, 0] == 1 and c[2, 1] == 1


def test_relative_positions_enter_the_output():
    net = make_net(max_rel_pos=3)
    obs, pos = make_set(5, seed=1)
    base = net(obs[None], pos[None]).mean
    shuffled = pos[torch.tensor([4, 2, 0, 3, 1])]
    assert not torch.allclose(net(obs[None], shuffled[None]).mean, base)
    net0 = make_net(max_rel_pos=0)
    torch.testing.assert_close(net0(obs[None], shuffled[None]).mean, net0(obs[None], pos[None]).mean, rtol=0, atol=0)


# -- symmetry, padding, masks ------------------------------------------------------------------
@pytest.mark.parametrize("arch", ARCHS)
def test_permutation_equivariant_policy_and_invariant_value(arch):
    net = make_net(arch, num_rl=5) if arch == "mlp" else make_net(arch)
    obs, pos = make_set(8, seed=2)
    perm = torch.randperm(8, generator=torch.Generator().manual_seed(0))
    a = net(obs[None], pos[None])
    b = net(obs[perm][None], pos[perm][None])
    torch.testing.assert_close(b.mean[0], a.mean[0][perm], rtol=0, atol=1e-12)
    torch.testing.assert_close(b.log_var[0], a.log_var[0][perm], rtol=0, atol=1e-12)
    assert torch.equal(b.controlled[0], a.controlled[0][perm])
    torch.testing.assert_close(net.value(obs[perm][None], pos[perm][None]), net.value(obs[None], pos[None]),
                               rtol=0, atol=1e-12)


@pytest.mark.parametrize("arch", ARCHS)
def test_padding_changes_nothing(arch):
    net = make_net(arch)
    obs, pos = make_set(6, seed=4)
    ref = net(obs[None], pos[None])
    ref_v = net.value(obs[None], pos[None])
    # pad with 5 garbage agents, interleaved, with positions that would reorder everything
    g_obs, g_pos = make_set(5, seed=99)
    g_obs = g_obs * 50 - 10
    idx = torch.tensor([0, 6, 1, 7, 2, 3, 8, 9, 4, 10, 5])
    all_obs = torch.cat([obs, g_obs])[idx]
    all_pos = torch.cat([pos, g_pos - 500])[idx]
    mask = idx < 6
    out = net(all_obs[None], all_pos[None], mask[None])
    torch.testing.assert_close(out.mean[0][mask], ref.mean[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(out.log_var[0][mask], ref.log_var[0], rtol=0, atol=1e-12)
    assert not out.controlled[0][~mask].any()
    assert torch.all(out.mean[0][~mask] == 0)
    torch.testing.assert_close(net.value(all_obs[None], all_pos[None], mask[None]), ref_v, rtol=0, atol=1e-12)
    # a batch of sets of different sizes gives each set's own numbers
    obs2, pos2 = make_set(3, seed=5)
    b_obs = torch.zeros(2, 6, 5, dtype=torch.float64)
    b_pos = torch.zeros(2, 6, dtype=torch.float64)
    b_obs[0], b_pos[0] = obs, pos
    b_obs[1, :3], b_pos[1, :3] = obs2, pos2
    b_mask = torch.arange(6)[None] < torch.tensor([[6], [3]])
    out = net(b_obs, b_pos, b_mask)
    torch.testing.assert_close(out.mean[1, :3], net(obs2[None], pos2[None]).mean[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(net.value(b_obs, b_pos, b_mask)[1], net.value(obs2[None], pos2[None])[0],
                               rtol=0, atol=1e-12)


def test_deleted_edges_are_not_attended():
    net = make_net()
    obs, pos = make_set(5, seed=6)
    edges = torch.ones(1, 5, 5, dtype=torch.bool)
    edges[0, 0, 3] = False
    a = net(obs[None], pos[None], None, edges)
    changed = obs.clone()
    changed[3] += 5.0
    b = net(changed[None], pos[None], None, edges)
    torch.testing.assert_close(b.mean[0, 0], a.mean[0, 0], rtol=0, atol=1e-12)  # 0 does not hear 3
    assert not torch.allclose(b.mean[0, 1], a.mean[0, 1])  # 1 does
    # the edge mask never deletes self-attention, even if asked to
    edges_self = torch.ones(1, 5, 5, dtype=torch.bool)
    edges_self[0, 2, 2] = False
    torch.testing.assert_close(net(obs[None], pos[None], None, edges_self).mean, net(obs[None], pos[None]).mean,
                               rtol=0, atol=0)


@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.parametrize("n", [0, 1, 40])
def test_set_sizes(arch, n):
    net = build_net(PolicyConfig(arch=arch), SPEC)
    obs, pos = make_set(n, seed=7, batch=3)
    obs, pos = obs.float(), pos.float()
    mask = torch.ones(3, n, dtype=torch.bool)
    if n:
        mask[1] = False  # one set in the batch is entirely padding: no AV on the road
    out = net(obs, pos, mask)
    v = net.value(obs, pos, mask)
    assert out.mean.shape == (3, n) and v.shape == (3,)
    assert torch.isfinite(out.mean).all() and torch.isfinite(out.log_var).all() and torch.isfinite(v).all()
    if arch == "attention":
        assert bool(out.controlled[0].all())
    else:
        assert int(out.controlled[0].sum()) == min(n, 5)
    actions = torch.randn(3, n)
    lp = D.joint_log_prob(actions, out.mean, out.log_var, out.controlled)
    (lp.sum() + v.sum() + D.joint_entropy(out.log_var, out.controlled).sum()).backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)
    if n:
        assert lp[1] == 0  # an empty step contributes nothing
    # the Policy API on an empty road
    pol = Policy(net, SPEC)
    res = pol.act(np.zeros((0, 5)), np.zeros(0))
    assert res.accel.shape == (0,)


def test_mlp_slots_are_the_first_num_rl_by_position():
    net = make_net("mlp", num_rl=3)
    obs, pos = make_set(6, seed=8)
    out = net(obs[None], pos[None])
    order = torch.argsort(pos)
    assert set(torch.nonzero(out.controlled[0]).flatten().tolist()) == set(order[:3].tolist())
    # the AVs beyond num_rl do not influence the controlled ones (truncation) ...
    changed = obs.clone()
    changed[order[3:]] += 7.0
    torch.testing.assert_close(net(changed[None], pos[None]).mean, out.mean, rtol=0, atol=0)
    # ... and fewer AVs than slots are zero-padded: slot input equals explicit zeros
    x, _ = net.slots(obs[None, :2], pos[None, :2], torch.ones(1, 2, dtype=torch.bool))
    assert x.shape == (1, 15) and torch.all(x[0, 10:] == 0)


# -- single-agent call -------------------------------------------------------------------------
@pytest.mark.parametrize("arch", ARCHS)
def test_single_agent_call_equals_batched(arch):
    pol = Policy(make_net(arch).float(), SPEC)
    obs, pos = make_set(9, seed=9)
    obs, pos = obs.float().numpy(), pos.numpy()
    batched = pol.act(obs, pos)
    rng = np.random.default_rng(0)
    for i in range(9):
        others = rng.permutation([j for j in range(9) if j != i])  # heard in any order
        a = pol.act_one(obs[i], pos[i], obs[others], pos[others])
        if batched.controlled[i]:
            assert a == pytest.approx(batched.accel[i], rel=1e-5, abs=1e-5)  # float32
        else:
            assert a is None


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
def test_single_agent_call_equals_batched_with_lost_neighbours(dtype, tol):
    """Lost messages/edge dropout: a node that heard only some neighbours computes its batched row."""
    net = make_net().to(dtype)
    obs, pos = make_set(10, seed=10)
    obs = obs.to(dtype)
    rng = np.random.default_rng(1)
    edges = torch.from_numpy(rng.random((10, 10)) > 0.4)
    with torch.no_grad():
        raw = net(obs[None], pos[None], None, edges[None])
        for i in range(10):
            heard = [j for j in range(10) if j != i and edges[i, j]]
            one = net.forward_one(torch.cat([obs[i:i + 1], obs[heard]]), torch.cat([pos[i:i + 1], pos[heard]]))
            assert float(one.mean) == pytest.approx(float(raw.mean[0, i]), abs=tol, rel=tol)
            assert float(one.log_var) == pytest.approx(float(raw.log_var[0, i]), abs=tol, rel=tol)
    alone = Policy(net.float(), SPEC).act_one(obs[0].float().numpy(), float(pos[0]))  # alone on the road
    assert np.isfinite(alone)


def test_act_clips_to_bounds_and_samples_reproducibly():
    pol = Policy.create(PolicyConfig(), SPEC, seed=0)
    with torch.no_grad():
        pol.net.pi_head.bias[:] = torch.tensor([5.0, 0.0])  # mean far above the bound
    obs, pos = make_set(4, seed=11)
    assert np.all(pol.act(obs.numpy(), pos.numpy()).accel == 1.5)
    with torch.no_grad():
        pol.net.pi_head.bias[:] = torch.tensor([0.0, 0.0])
    s1 = pol.act(obs.numpy(), pos.numpy(), deterministic=False, generator=torch.Generator().manual_seed(3)).accel
    s2 = pol.act(obs.numpy(), pos.numpy(), deterministic=False, generator=torch.Generator().manual_seed(3)).accel
    s3 = pol.act(obs.numpy(), pos.numpy(), deterministic=False, generator=torch.Generator().manual_seed(4)).accel
    assert np.array_equal(s1, s2) and not np.array_equal(s1, s3)
    assert np.all(np.abs(s1) <= 1.5)


def test_create_with_seed_is_reproducible():
    a = Policy.create(PolicyConfig(), SPEC, seed=5)
    b = Policy.create(PolicyConfig(), SPEC, seed=5)
    c = Policy.create(PolicyConfig(), SPEC, seed=6)
    assert a.policy_hash == b.policy_hash != c.policy_hash


def test_act_observations_by_id():
    class Obs:
        def __init__(self, f, p):
            self.features, self.position = f, p

    pol = Policy(make_net("mlp", num_rl=2).float(), SPEC)
    obs, pos = make_set(3, seed=12)
    d = {f"av{i}": Obs(obs[i].numpy(), float(pos[i])) for i in range(3)}
    acts = pol.act_observations(d)
    assert len(acts) == 2 and f"av{int(torch.argmax(pos))}" not in acts
    assert pol.act_observations({}) == {}


# -- distributions -----------------------------------------------------------------------------
def test_joint_log_prob_is_sum_of_agents():
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(4, 7, generator=g, dtype=torch.float64)
    log_var = torch.randn(4, 7, generator=g, dtype=torch.float64)
    actions = torch.randn(4, 7, generator=g, dtype=torch.float64)
    mask = torch.rand(4, 7, generator=g) > 0.3
    mean[~mask] = float("nan")  # whatever sits in padded slots must not leak
    joint = D.joint_log_prob(actions, mean, log_var, mask)
    for b in range(4):
        ref = sum(torch.distributions.Normal(mean[b, i], torch.exp(0.5 * log_var[b, i])).log_prob(actions[b, i])
                  for i in range(7) if mask[b, i])
        assert float(joint[b]) == pytest.approx(float(ref), abs=1e-10)
    # the joint density of a step is the product of the agents' densities
    b = 0
    dens = math.prod(math.exp(float(D.log_prob(actions[b, i], mean[b, i], log_var[b, i])))
                     for i in range(7) if mask[b, i])
    assert math.exp(float(joint[b])) == pytest.approx(dens, rel=1e-9)


def test_joint_entropy_and_kl_are_sums_of_agents():
    g = torch.Generator().manual_seed(1)
    m0, l0, m1, l1 = (torch.randn(3, 5, generator=g, dtype=torch.float64) for _ in range(4))
    mask = torch.tensor([[1, 1, 0, 1, 0], [0, 0, 0, 0, 0], [1, 1, 1, 1, 1]], dtype=torch.bool)
    p = torch.distributions.Normal(m0, torch.exp(0.5 * l0))
    q = torch.distributions.Normal(m1, torch.exp(0.5 * l1))
    torch.testing.assert_close(D.joint_entropy(l0, mask), (p.entropy() * mask).sum(-1))
    torch.testing.assert_close(D.joint_kl(m0, l0, m1, l1, mask), (torch.distributions.kl_divergence(p, q) * mask).sum(-1))
    assert D.joint_kl(m0, l0, m0, l0, mask).abs().max() < 1e-12
