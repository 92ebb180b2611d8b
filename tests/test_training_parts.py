"""The PPO trainer's parts, one at a time: the losses, GAE and the KL rule by hand, the split policy/value
update against the joint one, compiled against eager, and the rollouts, batches and worker pools.

The training runs themselves (reproducible, resumed, warm-started, learning) and the CLI are in
test_training_runs.py."""

from __future__ import annotations

import copy
import dataclasses
import re

import numpy as np
import pytest
import torch
from training_util import value_update_here_and_in_worker_0

from fleet_policy import ObservationSpec, PolicyConfig, build_net
from training import objective, ppo, value_update
from training.batch import Batch, epoch_minibatches, make_batch, pad_batch
from training.batch_order import by_width
from training.compiled import Compiled
from training.config import SAVED_BEFORE
from training.envs import EnvSpec
from training.rollout import Job, RolloutPool, numpy_actor, run_episode
from training.toy import FEATURE_NAMES, ToyRoad


# -- hand computations -----------------------------------------------------------------------------
def test_clipped_surrogate_matches_hand_computation():
    # two steps with 2 and 1 AVs: per-step log-ratio is the SUM over the step's AVs
    new_lp = torch.tensor([[0.1, 0.2], [-0.5, 0.0]])
    old_lp = torch.tensor([[0.0, 0.0], [0.0, 0.0]])
    mask = torch.tensor([[True, True], [True, False]])
    logratio = torch.where(mask, new_lp - old_lp, 0).sum(-1)  # [0.3, -0.5]
    ratio = logratio.exp()
    adv = torch.tensor([1.0, -2.0])
    loss = objective.clipped_surrogate_loss(ratio, adv, 0.2)
    # step 0: r = e^0.3 = 1.3499 > 1.2, A > 0 -> min(1.3499*1, 1.2*1) = 1.2
    # step 1: r = e^-0.5 = 0.6065 < 0.8, A < 0 -> min(0.6065*-2, 0.8*-2) = -1.6
    assert float(loss.detach()) == pytest.approx(-(1.2 + -1.6) / 2, abs=1e-6)
    # inside the clip range the surrogate is just r*A
    r = torch.tensor([1.1, 0.95])
    assert float(objective.clipped_surrogate_loss(r, adv, 0.3)) == pytest.approx(-(1.1 * 1.0 + 0.95 * -2.0) / 2)


def test_ppo_loss_on_a_tiny_batch_matches_hand_computation():
    """The full objective, recomputed by hand from the network's outputs for a 2-step batch."""
    torch.manual_seed(0)
    net = build_net(PolicyConfig(), ObservationSpec(FEATURE_NAMES)).double()
    obs = torch.rand(2, 3, 5, dtype=torch.float64)
    pos = torch.tensor([[10.0, 50.0, 0.0], [30.0, 20.0, 5.0]], dtype=torch.float64)
    mask = torch.tensor([[True, True, False], [True, True, True]])
    actions = torch.tensor([[0.3, -0.4, 0.0], [1.0, 0.2, -0.1]], dtype=torch.float64)
    with torch.no_grad():
        out0 = net(obs, pos, mask)
    old_mean = out0.mean + 0.05
    old_lv = out0.log_var - 0.1
    normal = lambda m, lv: torch.distributions.Normal(m, torch.exp(0.5 * lv))  # noqa: E731
    old_logp = torch.where(mask, normal(old_mean, old_lv).log_prob(actions), 0).sum(-1)
    adv = torch.tensor([0.7, -1.3], dtype=torch.float64)
    ret = torch.tensor([0.2, -0.4], dtype=torch.float64)
    old_v = torch.tensor([0.1, 0.0], dtype=torch.float64)
    mb = {"obs": obs, "pos": pos, "mask": mask, "ctl": mask, "actions": actions, "edges": None,
          "pi_graph": None, "vf_graph": None}
    loss, stats = objective.policy_loss(net, mb, old_logp, old_mean, old_lv, adv, torch.tensor(0.2), 0.3, 0.01)
    v_loss = value_update.critic_loss(net, mb, old_v, ret, None)
    with torch.no_grad():
        out = net(obs, pos, mask)
        new_logp = torch.where(mask, normal(out.mean, out.log_var).log_prob(actions), 0).sum(-1)
        ratio = torch.exp(new_logp - old_logp)
        surr = [min(float(r) * float(a), min(max(float(r), 0.7), 1.3) * float(a)) for r, a in zip(ratio, adv)]
        l_clip = -sum(surr) / 2
        ent = float(torch.where(mask, normal(out.mean, out.log_var).entropy(), 0).sum(-1).mean())
        kl = float(torch.where(mask, torch.distributions.kl_divergence(normal(old_mean, old_lv),
                                                                         normal(out.mean, out.log_var)), 0).sum(-1).mean())
        v = net.value(obs, pos, mask, normalised=True)
        l_v = 0.5 * float(((v - ret) ** 2).mean())
    assert float(stats[0]) == pytest.approx(l_clip, rel=1e-9)
    assert float(stats[1]) == pytest.approx(ent, rel=1e-9)
    assert float(stats[2]) == pytest.approx(kl, rel=1e-9)
    assert float(v_loss.detach()) == pytest.approx(l_v, rel=1e-9)
    assert float(loss.detach()) == pytest.approx(l_clip - 0.01 * ent + 0.2 * kl, rel=1e-9)


def _split_and_joint_updates(iterations: int):
    """One tiny batch updated twice: with the joint loss on one Adam, and as the trainer does it (the
    policy's half here, the value's half by ``run_value_update`` on another copy of the network)."""
    torch.manual_seed(1)
    net = build_net(PolicyConfig(), ObservationSpec(FEATURE_NAMES)).double()
    T, N = 6, 3
    counts = torch.tensor([1, 2, 3, 3, 2, 1])
    mask = torch.arange(N)[None] < counts[:, None]
    obs, pos = torch.rand(T, N, 5, dtype=torch.float64), torch.rand(T, N, dtype=torch.float64) * 100
    with torch.no_grad():
        out0 = net(obs, pos, mask)
    old_mean, old_lv = out0.mean + 0.05, out0.log_var - 0.1
    b = Batch(obs, pos, mask, mask, torch.randn(T, N, dtype=torch.float64), old_mean, old_lv, None, counts,
              np.zeros(T), [slice(0, T)])
    b.add_graphs(net)
    old_logp = ppo.D.joint_log_prob(b.actions, old_mean, old_lv, mask)
    adv, ret, old_v = torch.randn(T, dtype=torch.float64), torch.randn(T, dtype=torch.float64), torch.zeros(T, dtype=torch.float64)
    cfg = ppo.PPOConfig(minibatch_steps=3, vf_coef=0.5, max_grad_norm=0.5, compile=False)
    perms = torch.stack([torch.randperm(T, generator=torch.Generator().manual_seed(e)) for e in range(2)])

    def minibatches():
        for perm in perms:
            for k in range(2):
                idx = perm[k * 3:(k + 1) * 3]
                mb = b.minibatch(idx)
                n = mb["obs"].shape[1]
                yield idx, mb, (old_logp[idx], old_mean[idx, :n], old_lv[idx, :n], adv[idx], torch.tensor(0.2), 0.3, 0.01)

    joint = copy.deepcopy(net)
    joint_opt = torch.optim.Adam(joint.parameters(), lr=1e-2, eps=1e-5, fused=True)
    split = copy.deepcopy(net)
    split_opt = torch.optim.Adam(split.parameters(), lr=1e-2, eps=1e-5, fused=True)
    worker = copy.deepcopy(net)  # rollout worker 0's own copy
    for _ in range(iterations):
        for idx, mb, args in minibatches():
            loss = objective.policy_loss(joint, mb, *args)[0] + 0.5 * value_update.critic_loss(joint, mb, old_v[idx], ret[idx], None)
            joint_opt.zero_grad()
            loss.backward()
            for params in ([p for k, p in joint.named_parameters() if not k.startswith("vf")],
                           [p for k, p in joint.named_parameters() if k.startswith("vf")]):
                torch.nn.utils.clip_grad_norm_(params, 0.5)
            joint_opt.step()
        job = value_update.value_job(split, split_opt, b, old_v, ret, perms, 2, cfg)
        for _, mb, args in minibatches():
            loss = objective.policy_loss(split, mb, *args)[0]
            split_opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_([p for k, p in split.named_parameters() if not k.startswith("vf")], 0.5)
            split_opt.step()
        value_update.apply_result(split, split_opt, value_update.run_value_update(worker, job, Compiled(value_update.critic_loss, False)))
    return net, joint, joint_opt, split, split_opt


@pytest.mark.parametrize("iterations", [1, 2])
def test_split_update_equals_the_joint_update(iterations):
    """Policy and value share no parameter: updating them apart (the value in another process) is the
    joint PPO update, Adam state included, from one iteration to the next."""
    before, joint, joint_opt, split, split_opt = _split_and_joint_updates(iterations)
    moved = 0
    for (k, a), b in zip(joint.named_parameters(), split.parameters()):
        torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-12, msg=k)
        sa, sb = joint_opt.state[a], split_opt.state[b]
        assert float(sb["step"]) == float(sa["step"]) == 4 * iterations, k
        torch.testing.assert_close(sb["exp_avg"], sa["exp_avg"], rtol=1e-12, atol=1e-12, msg=k)
        torch.testing.assert_close(sb["exp_avg_sq"], sa["exp_avg_sq"], rtol=1e-12, atol=1e-12, msg=k)
        moved += k.startswith("vf") and not torch.equal(a, dict(before.named_parameters())[k])
    assert moved > 0  # the value network did learn


def _random_steps(seed: int, B: int, N: int, fewest: int):
    """A fresh attention net and B random steps of ``fewest``..N AVs, padded to N: (net, counts, mask, obs, pos)."""
    torch.manual_seed(seed)
    net = build_net(PolicyConfig(), ObservationSpec(FEATURE_NAMES))
    counts = torch.randint(fewest, N + 1, (B,))
    mask = torch.arange(N)[None] < counts[:, None]
    return net, counts, mask, torch.rand(B, N, 5), torch.rand(B, N, dtype=torch.float64) * 100


def test_compiled_losses_equal_the_eager_ones():
    """Compiled, the attention's products are broadcast-multiply-sums instead of matmuls: the same
    numbers (to float32 rounding), gradients included."""
    B, N = 16, 5
    net, counts, mask, obs, pos = _random_steps(2, B, N, fewest=1)
    with torch.no_grad():
        out0 = net(obs, pos, mask)
    b = Batch(obs, pos, mask, mask, torch.randn(B, N), out0.mean + 0.05, out0.log_var - 0.1, None, counts,
              np.zeros(B), [slice(0, B)])
    b.add_graphs(net)
    mb = b.minibatch(torch.arange(B))
    old_logp = ppo.D.joint_log_prob(b.actions, b.old_mean, b.old_lv, mask)
    adv, ret = torch.randn(B), torch.randn(B)
    halves = [(objective.policy_loss, lambda f: f(net, mb, old_logp, b.old_mean, b.old_lv, adv, torch.tensor(0.2), 0.3, 0.01)[0]),
              (value_update.critic_loss, lambda f: f(net, mb, torch.zeros(B), ret, None))]
    for fn, call in halves:
        grads = []
        for f in (fn, torch.compile(fn, dynamic=False)):
            net.zero_grad(set_to_none=True)
            loss = call(f)
            loss.backward()
            grads.append([loss.detach()] + [p.grad.clone() for p in net.parameters() if p.grad is not None])
        assert len(grads[0]) == len(grads[1]) > 1
        for eager, compiled in zip(*grads):
            torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-6)


def test_old_values_in_compiled_bucketed_chunks_equal_one_eager_pass():
    B, N = 14, 6
    net, counts, mask, obs, pos = _random_steps(3, B, N, fewest=0)
    b = Batch(obs, pos, mask, mask, torch.zeros(B, N), torch.zeros(B, N), torch.zeros(B, N), None, counts,
              np.zeros(B), [slice(0, B)])
    b.add_graphs(net)
    with torch.no_grad():
        expected = net.value(obs, pos, mask)
    pb = pad_batch(b, 8)  # as the trainer pads it for compiled code
    # chunks of 4 steps, widths cut to their buckets; the last chunk is 2 steps padded to 4
    compiled = ppo.old_values(net, pb, Compiled(ppo.state_values, True), bucketed=True, chunk=4)
    torch.testing.assert_close(compiled, expected, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(ppo.old_values(net, b, chunk=5), expected)


def test_compiled_loss_falls_back_to_eager_once_and_keeps_real_errors(monkeypatch):
    def broken(*args):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(torch, "compile", lambda fn, dynamic: broken)
    loss = Compiled(lambda x: 2 * x, compile=True)
    with pytest.warns(UserWarning, match="torch.compile failed.*no C.. compiler"):
        assert loss(3) == 6
    assert loss.fn is loss.eager and loss(4) == 8  # eager from then on
    with pytest.raises(TypeError):  # an error of the loss itself is not hidden
        loss(None)


def test_value_loss_clipping():
    v, ret, old = torch.tensor([3.0, 0.0]), torch.tensor([0.0, 0.0]), torch.tensor([0.0, 0.5])
    assert float(value_update.value_loss(v, ret, old, None)) == pytest.approx(0.5 * (9 + 0) / 2)
    # clip 1: step 0's clipped value is 1 -> max(9, 1) = 9; step 1: clipped 0 -> max(0, 0)
    assert float(value_update.value_loss(v, ret, old, 1.0)) == pytest.approx(0.5 * (9 + 0) / 2)
    v2 = torch.tensor([-0.2, 0.0])
    old2 = torch.tensor([-3.0, 0.0])  # clipped prediction -2.0 is worse than -0.2: it counts
    assert float(value_update.value_loss(v2, ret, old2, 1.0)) == pytest.approx(0.5 * (4.0 + 0) / 2)


def test_gae_matches_hand_computation():
    r = np.array([1.0, 0.0, 2.0])
    v = np.array([0.5, 1.0, 1.5])
    g, lam = 0.9, 0.8
    adv, ret = objective.compute_gae(r, v, bootstrap=2.0, gamma=g, lam=lam)
    d2 = 2.0 + g * 2.0 - 1.5
    d1 = 0.0 + g * 1.5 - 1.0
    d0 = 1.0 + g * 1.0 - 0.5
    a2 = d2
    a1 = d1 + g * lam * a2
    a0 = d0 + g * lam * a1
    np.testing.assert_allclose(adv, [a0, a1, a2])
    np.testing.assert_allclose(ret, adv + v)
    # terminal (bootstrap 0) and lambda = 1 gives discounted returns minus values
    adv, ret = objective.compute_gae(r, v, 0.0, g, 1.0)
    np.testing.assert_allclose(ret, [1 + g * 0 + g * g * 2, 0 + g * 2, 2])


def test_adaptive_kl_rule():
    assert objective.update_kl_coef(0.2, 0.05, 0.02) == pytest.approx(0.3)
    assert objective.update_kl_coef(0.2, 0.005, 0.02) == pytest.approx(0.1)
    assert objective.update_kl_coef(0.2, 0.02, 0.02) == 0.2


# -- rollouts and batches --------------------------------------------------------------------------
def _net(arch="attention"):
    return build_net(PolicyConfig(arch=arch, num_rl=3), ObservationSpec(FEATURE_NAMES)).eval()


def test_run_episode_records_a_reproducible_trajectory():
    net = _net()
    env = ToyRoad()
    a = run_episode(env, numpy_actor(net), Job(0, 11, 5, edge_dropout=0.3), (-1.5, 1.5))
    b = run_episode(env, numpy_actor(net), Job(0, 11, 5, edge_dropout=0.3), (-1.5, 1.5))
    c = run_episode(env, numpy_actor(net), Job(0, 11, 6, edge_dropout=0.3), (-1.5, 1.5))
    for f in ("counts", "obs", "pos", "actions", "controlled", "rewards", "edges"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert not np.array_equal(a.actions, c.actions)
    assert a.steps == 60 and a.counts.sum() == len(a.obs) == len(a.actions)
    assert len(a.edges) == int((a.counts ** 2).sum())
    assert a.metrics["return"] == pytest.approx(a.rewards.sum())
    assert not a.terminated and len(a.final_obs) == len(a.final_pos)


def test_make_batch_pads_every_step():
    net = _net()
    env = ToyRoad()
    trajs = [run_episode(env, numpy_actor(net), Job(e, 20 + e, e, edge_dropout=0.2), (-1.5, 1.5)) for e in range(3)]
    b = make_batch(trajs)
    assert len(b) == sum(t.steps for t in trajs)
    assert b.obs.shape[1] == max(int(t.counts.max()) for t in trajs)
    t1 = trajs[1]
    start = trajs[0].steps
    row = int(t1.counts[:7].sum())
    k = start + 7
    n = int(t1.counts[7])
    assert torch.equal(b.obs[k, :n], torch.from_numpy(t1.obs[row:row + n]))
    assert torch.equal(b.mask[k], torch.arange(b.obs.shape[1]) < n)
    assert torch.all(b.obs[k, n:] == 0)
    e_off = int((t1.counts[:7] ** 2).sum())
    assert torch.equal(b.edges[k, :n, :n], torch.from_numpy(t1.edges[e_off:e_off + n * n].reshape(n, n)))
    # the Gaussians the workers sampled from (numpy) are the torch network's, and the batched
    # value pass equals per-step calls
    b.add_graphs(net)
    v = ppo.old_values(net, b, chunk=50)
    with torch.no_grad():
        out = net(b.obs[k:k + 1, :n], b.pos[k:k + 1, :n], None, b.edges[k:k + 1, :n, :n])
        v_k = net.value(b.obs[k:k + 1, :n], b.pos[k:k + 1, :n])
    torch.testing.assert_close(b.old_mean[k, :n], out.mean[0])
    torch.testing.assert_close(b.old_lv[k, :n], out.log_var[0])
    torch.testing.assert_close(v[k:k + 1], v_k)
    with torch.no_grad():
        full = net(b.obs, b.pos, b.mask, b.edges)
    torch.testing.assert_close(b.old_mean, full.mean)  # every step, padding included (zeros)
    # padding to a fixed width (compiled path) changes no number
    pb = pad_batch(b, b.obs.shape[1] + 3)
    mb = pb.minibatch(torch.tensor([k]), pb.obs.shape[1])
    with torch.no_grad():
        out2 = net(mb["obs"], mb["pos"], mb["mask"], mb["edges"], graph=mb["pi_graph"])
    torch.testing.assert_close(out2.mean[0, :n], out.mean[0])


def test_each_minibatch_is_cut_to_its_own_largest_av_set():
    # one step with 9 AVs among steps of at most 5: only its minibatch is wide
    counts = torch.tensor([2, 5, 1, 9, 3, 4, 0, 2, 5, 1, 2, 3])
    T, N = len(counts), 12  # padded to the bucket of 9, as the trainer pads for compiled losses
    obs = torch.arange(T * N, dtype=torch.float32).view(T, N, 1)
    graph = (torch.arange(T * N * N).view(T, N, N), torch.ones(T, N, N, dtype=torch.bool))
    tensors = {"obs": obs, "vf_graph": graph, "ret": torch.arange(T, dtype=torch.float32)}
    perm = torch.tensor([3, 0, 7, 11, 1, 4, 5, 8, 2, 6, 9, 10])
    for bucketed, widths in ((True, [12, 8, 4]), (False, [9, 5, 2])):
        mbs = list(epoch_minibatches(tensors, counts, perm, 4, 3, bucketed))
        assert [mb["obs"].shape[1] for mb in mbs] == widths
        for k, mb in enumerate(mbs):
            rows, n = perm[4 * k:4 * (k + 1)], widths[k]
            assert torch.equal(mb["obs"], obs[rows, :n])
            assert torch.equal(mb["vf_graph"][0], graph[0][rows, :n, :n])
            assert torch.equal(mb["ret"], tensors["ret"][rows])


def test_by_width_groups_steps_of_one_av_count_and_keeps_the_random_remainder_out():
    counts = torch.tensor([2, 5, 1, 9, 3, 4, 0, 2, 5, 1, 2, 3, 7])
    perm = torch.tensor([3, 0, 7, 11, 1, 4, 5, 8, 2, 6, 9, 10, 12])
    order = by_width(perm, counts, 4, 3, torch.Generator().manual_seed(0))
    assert sorted(order.tolist()) == list(range(13))  # still a permutation of every step
    assert order[-1] == 12  # the step perm leaves out sits out, though 7 AVs is among the widest
    chunks = [order[4 * k:4 * (k + 1)] for k in range(3)]
    # by hand: perm's first 12 steps have counts 9 2 2 3 5 4 0 5 1 1 2 3; sorted, 0 1 1 2 | 2 2 3 3 | 4 5 5 9
    assert sorted(sorted(counts[c].tolist()) for c in chunks) == [[0, 1, 1, 2], [2, 2, 3, 3], [4, 5, 5, 9]]
    # ties keep perm's order: the two 1-AV steps come in perm's order (2 before 9)
    low = next(c for c in chunks if int(counts[c].min()) == 0).tolist()
    assert low.index(2) < low.index(9)
    # the minibatch order is shuffled by the generator, and reproduced by it
    orders = {tuple(by_width(perm, counts, 4, 3, torch.Generator().manual_seed(s)).tolist()) for s in range(20)}
    assert len(orders) > 1
    assert torch.equal(order, by_width(perm, counts, 4, 3, torch.Generator().manual_seed(0)))
    # fewer steps than a minibatch: one minibatch of them all, sorted (as epoch_minibatches cuts it)
    short = by_width(perm[:3], counts, 4, 1, torch.Generator().manual_seed(0))
    assert short.tolist() == [0, 7, 3]  # 2, 2 and 9 AVs, ties in perm's order


def test_by_width_minibatches_pad_less_than_random_ones():
    gen = torch.Generator().manual_seed(1)
    counts = torch.randint(1, 30, (1200,), generator=gen)
    perm = torch.randperm(1200, generator=gen)

    def padded(order):
        mbs = epoch_minibatches({"ret": torch.zeros(1200)}, counts, order, 100, 12, bucketed=False)
        return sum(100 * int(counts[order[100 * k:100 * (k + 1)]].max()) for k, _ in enumerate(mbs))

    real = int(counts.sum())
    assert padded(perm) > 1.8 * real  # random minibatches pad to nearly their widest
    assert padded(by_width(perm, counts, 100, 12, gen)) < 1.1 * real


# Every setting a run may have been saved without: (the value it then trained with, another value).
OTHER_THAN_SAVED_BEFORE = {"reward": "demand", "minibatch_order": "by-width", "ratio": "per-agent", "action_mean": "tanh",
                           "feature_scale": "unit", "critic": "global", "view": "global", "hears": "avs+roadside",
                           "roadside_range": 150.0}


@pytest.mark.parametrize("name", sorted(SAVED_BEFORE))
def test_a_run_saved_before_a_setting_resumes_only_as_it_trained(name, tmp_path):
    cfg = ppo.PPOConfig(scenario="merge2", timesteps=10, out=str(tmp_path), resume=True)
    torch.save({"config": {k: v for k, v in cfg.to_dict().items() if k != name}}, tmp_path / ppo.STATE_FILE)
    old, other = SAVED_BEFORE[name], OTHER_THAN_SAVED_BEFORE[name]
    assert ppo.load_state(dataclasses.replace(cfg, **{name: old}), tmp_path / ppo.STATE_FILE) is not None
    with pytest.raises(ppo.TrainingError, match=re.escape(f"{name} was {old!r}, now {other!r}")):
        ppo.load_state(dataclasses.replace(cfg, **{name: other}), tmp_path / ppo.STATE_FILE)


def test_worker_pool_gives_the_same_trajectories_as_in_process():
    net = _net()
    spec = ObservationSpec(FEATURE_NAMES)
    jobs = [Job(e, 30 + e, 100 + e, edge_dropout=0.1) for e in range(4)]
    with RolloutPool(EnvSpec("toy"), net.config.to_dict(), spec.to_dict(), (-1.5, 1.5), workers=0) as local:
        local.set_weights(net.state_dict())
        a = local.run(jobs)
    with RolloutPool(EnvSpec("toy"), net.config.to_dict(), spec.to_dict(), (-1.5, 1.5), workers=2) as pool:
        pool.set_weights(net.state_dict())
        b = pool.run(jobs)
    assert [t.episode for t in b] == [0, 1, 2, 3]
    assert {t.worker for t in b} == {0, 1}
    for x, y in zip(a, b):
        assert np.array_equal(x.actions, y.actions) and np.array_equal(x.rewards, y.rewards)


def test_worker_failure_is_reported():
    spec = ObservationSpec(FEATURE_NAMES)
    net = _net()
    with RolloutPool(EnvSpec("toy", {"horizon": "bad"}), net.config.to_dict(), spec.to_dict(), (-1.5, 1.5),
                     workers=1) as pool:
        with pytest.raises(Exception, match="rollout worker failed"):
            pool.run([Job(0, 1, 1)])


def test_value_update_runs_the_same_in_worker_0_and_reports_its_failure():
    net = _net()
    spec = ObservationSpec(FEATURE_NAMES)
    env = ToyRoad()
    b = make_batch([run_episode(env, numpy_actor(net), Job(e, 40 + e, e), (-1.5, 1.5)) for e in range(2)])
    b.add_graphs(net)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, eps=1e-5, fused=True)
    perms = torch.stack([torch.randperm(len(b), generator=torch.Generator().manual_seed(e)) for e in range(2)])
    cfg = ppo.PPOConfig(minibatch_steps=32, compile=False)
    job = value_update.value_job(net, opt, b, torch.zeros(len(b)), torch.randn(len(b)), perms, len(b) // 32, cfg)
    local, remote = value_update_here_and_in_worker_0(net, job)
    assert local.mean_loss == remote.mean_loss > 0
    for k, w in local.weights.items():
        assert torch.equal(w, remote.weights[k]), k
        assert not torch.equal(w, job.weights[k]), k  # it learned
        assert float(local.adam_state[k]["step"]) == 2 * (len(b) // 32)
    bad = dataclasses.replace(job, perms=perms + len(b))  # steps that do not exist
    with RolloutPool(EnvSpec("toy"), net.config.to_dict(), spec.to_dict(), (-1.5, 1.5), workers=1) as pool:
        pool.start_value_update(bad)
        with pytest.raises(Exception, match="rollout worker failed:(.|\n)*index"):
            pool.finish_value_update()
