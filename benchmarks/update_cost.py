"""`avfleet bench --sections update`: what an epoch of the PPO update costs with minibatches of random
steps against minibatches by width (`--minibatch-order`), on the same batch.

One iteration's batch is collected twice from a training run's scenario: with an untrained policy
of the run's architecture (from scratch, an untrained policy keeps about twice the AVs of a trained
one on the road) and with the run's own weights. On each, the policy's half of the update (the
value's half, in rollout worker 0, mirrors it) runs a first epoch per order (compiling every width
it cuts that is not compiled yet: random first, so by width compiles only the narrower widths),
then ``repeats`` timed epochs per order, alternated. Beside the seconds per epoch:
the padded AV tokens and attention pairs the minibatches hold over the real ones.
"""

from __future__ import annotations

import dataclasses
import statistics
import tempfile
import time
from typing import Any

from benchmarks.sections import shown

ORDERS = ("random", "by-width")


def padding(counts, order, steps: int, minibatches: int) -> tuple[float, float]:
    """(padded tokens / real tokens, padded attention pairs / real pairs) of an epoch in ``order``,
    each minibatch padded to its widest step (unbucketed)."""
    used = order[:steps * minibatches].view(minibatches, steps)
    widest = counts[used].max(dim=1).values.double()
    real = counts[used].double()
    return float(steps * widest.sum() / real.sum()), float(steps * (widest ** 2).sum() / (real ** 2).sum())


def collect_batch(run, weights: dict | None, work: str) -> tuple[Any, Any, Any]:
    """One iteration's batch from ``run``'s scenario: (the trainer's Run, the batch, old log-probs)."""
    from training import ppo

    cfg = dataclasses.replace(run.config, out=work, resume=False, progress=False, init_from=None, workers=2,
                              timesteps=1, compile=True)
    trainer = ppo.open_run(cfg)
    try:
        if weights is not None:
            trainer.net.load_state_dict(weights)
        trainer.iteration = 1
        trajs = ppo.collect(trainer)
        b, _, old_logp, _ = ppo.old_policy_quantities(trainer, trajs)
    finally:
        trainer.close()
    return trainer, b, old_logp


def epoch_seconds(trainer, b, old_logp, order) -> float:
    """One epoch of the policy's half of the update over the steps in ``order`` (a permutation)."""
    import torch

    from training.batch import epoch_minibatches

    cfg, net = trainer.cfg, trainer.net
    n_mb = max(len(b) // cfg.minibatch_steps, 1)
    per_step = {**b.tensors(), "old_logp": old_logp, "adv": torch.ones(len(b))}
    net.train()
    t = time.perf_counter()
    for mb in epoch_minibatches(per_step, b.counts, order, cfg.minibatch_steps, n_mb, True):
        loss, _ = trainer.loss_fn(net, mb, mb["old_logp"], mb["old_mean"], mb["old_lv"], mb["adv"],
                                  torch.tensor(trainer.kl_coef), cfg.clip_coef, cfg.ent_coef)
        trainer.optimizer.zero_grad(set_to_none=True)
        loss.backward()  # no optimiser step: every epoch times the same weights
    return time.perf_counter() - t


def one_batch(trainer, b, old_logp, repeats: int) -> dict:
    import torch

    from training.batch_order import by_width

    cfg = trainer.cfg
    n_mb = max(len(b) // cfg.minibatch_steps, 1)
    gen = torch.Generator().manual_seed(0)

    def order(kind: str):
        perm = torch.randperm(len(b), generator=gen)
        return by_width(perm, b.counts, cfg.minibatch_steps, n_mb, gen) if kind == "by-width" else perm

    first = {kind: epoch_seconds(trainer, b, old_logp, order(kind)) for kind in ORDERS}  # compiles its widths
    times = {kind: [] for kind in ORDERS}
    for _ in range(repeats):  # alternated, so a slow moment of the machine hits both
        for kind in ORDERS:
            times[kind].append(epoch_seconds(trainer, b, old_logp, order(kind)))
    out = {"steps": len(b), "avs_mean": float(b.counts.double().mean()), "avs_max": int(b.counts.max())}
    for kind in ORDERS:
        tokens, pairs = padding(b.counts, order(kind), cfg.minibatch_steps, n_mb)
        out[kind] = {"s_per_epoch": statistics.median(times[kind]), "first_epoch_s": first[kind], "tokens": tokens,
                     "pairs": pairs}
    out["ratio"] = out["random"]["s_per_epoch"] / out["by-width"]["s_per_epoch"]
    return out


def section_update(run, repeats: int) -> dict:
    import torch

    res = {"run": shown(run.path), "minibatch_steps": run.config.minibatch_steps, "repeats": repeats}
    torch.set_num_threads(1)  # as the trainer's policy half (`--threads 1`)
    for name, weights in (("untrained", None), ("trained", run.state["net"])):
        with tempfile.TemporaryDirectory(prefix="avfleet-bench-update-") as work:
            trainer, b, old_logp = collect_batch(run, weights, work)
            res[name] = one_batch(trainer, b, old_logp, repeats)
    return res


def markdown(res: dict) -> list[str]:
    lines = [f"## The PPO update per epoch, minibatches of {res['minibatch_steps']} steps (`{res['run']}`'s "
             f"scenario; medians of {res['repeats']} alternated epochs)", "",
             "The policy's half of one epoch (forward and backward, compiled, one thread) on one iteration's batch, "
             "with minibatches of random steps and by width; padding is the AV tokens and attention pairs the "
             "minibatches hold over the real ones.", "",
             "| policy | steps | AVs (mean / max) | order | first epoch s (compiling) | s per epoch | padded tokens "
             "| padded pairs | random / by width |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name in ("untrained", "trained"):
        r = res[name]
        for kind in ORDERS:
            ratio = f"{r['ratio']:.2f}x" if kind == "by-width" else ""
            k = r[kind]
            lines.append(f"| {name} | {r['steps']} | {r['avs_mean']:.1f} / {r['avs_max']} | {kind} | "
                         f"{k['first_epoch_s']:.1f} | {k['s_per_epoch']:.2f} | {k['tokens']:.2f}x | {k['pairs']:.2f}x "
                         f"| {ratio} |")
    return lines
