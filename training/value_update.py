"""The value network's half of a PPO update, run beside the policy's half.

The policy and the value function are separate networks (no shared parameter), so
the gradient of the PPO objective L = L_pi + vf_coef * L_V splits: the policy's parameters only
ever see dL_pi, the value's only vf_coef * dL_V, and Adam treats every parameter on its own. The
value's epochs can therefore run in another process at the same time as the policy's, on the
same minibatches, and give what the joint update gives. On two cores that is what makes the
update fast: the two halves cost about the same, and compiled torch code holds the GIL, so two
threads of one process cannot overlap them.

``ValueJob`` carries everything the half needs (the critic's inputs from the batch, the minibatch
order, the value weights and their Adam state); ``run_value_update`` is the one implementation,
called in rollout worker 0 while the trainer runs the policy's epochs, or in the trainer itself
with no workers. The critic is the policy network's value half (``--critic local``) or the
centralised critic over the global state (``global``, training/global_critic.py); both name
their parameters vf*, and the job says which one it updates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from .batch import AV_BUCKET, VEHICLE_BUCKET, epoch_minibatches
from .compiled import Compiled
from .global_critic import GlobalCritic

VALUE_PREFIX = "vf"  # the value network's parameters are named vf* (trunk and head)


def value_parameters(net) -> list[tuple[str, torch.nn.Parameter]]:
    return [(k, p) for k, p in net.named_parameters() if k.startswith(VALUE_PREFIX)]


def value_loss(v: torch.Tensor, ret: torch.Tensor, v_old: torch.Tensor, clip: float | None) -> torch.Tensor:
    """0.5 E[(V - R)^2], with RLlib's clipping of the value change to +-clip when given."""
    unclipped = (v - ret) ** 2
    if clip is None:
        return 0.5 * unclipped.mean()
    v_clipped = v_old + torch.clamp(v - v_old, -clip, clip)
    return 0.5 * torch.max(unclipped, (v_clipped - ret) ** 2).mean()


def critic_loss(net, mb: dict, old_v, ret, vf_clip: float | None) -> torch.Tensor:
    """L_V on one minibatch; ``ret`` and ``old_v`` in the value network's normalised units (PopArt)."""
    v = net.value(mb["obs"], mb["pos"], mb["mask"], graph=mb["vf_graph"], normalised=True)
    return value_loss(v, ret, old_v, vf_clip)


def global_critic_loss(critic: GlobalCritic, mb: dict, old_v, ret, vf_clip: float | None) -> torch.Tensor:
    """L_V of the centralised critic on one minibatch of global states, in its normalised units."""
    v = critic.value(mb["global_vehicles"], mb["global_mask"], mb["global_scalars"], normalised=True)
    return value_loss(v, ret, old_v, vf_clip)


# each --critic's loss
CRITIC_LOSSES = {"local": critic_loss, "global": global_critic_loss}


@dataclass
class ValueJob:
    critic: str                            # which critic: --critic local or global
    weights: dict[str, torch.Tensor]       # the value parameters, by name
    adam_state: dict[str, dict]            # their Adam state, by name ({} before the first update)
    adam_group: dict[str, Any]             # lr, betas, eps, ... of the trainer's optimiser
    inputs: dict[str, Any]                 # the critic's per-step inputs from the padded batch, by name
    counts: torch.Tensor                   # (T,) rows per step its minibatches are cut by: AVs, or vehicles
    bucketed: bool                         # minibatch widths rounded up to buckets (compiled loss)
    bucket: int                            # of this many rows
    old_v: torch.Tensor                    # (T,) normalised
    ret: torch.Tensor                      # (T,) normalised
    perms: torch.Tensor                    # (epochs, T): each epoch's order of the steps
    minibatches: int                       # per epoch (the remainder of a permutation sits out)
    minibatch_steps: int
    vf_coef: float
    vf_clip: float | None
    max_grad_norm: float | None
    compile: bool


@dataclass
class ValueResult:
    weights: dict[str, torch.Tensor]
    adam_state: dict[str, dict]
    mean_loss: float                       # L_V averaged over every minibatch step


def run_value_update(net, job: ValueJob, loss_fn: Compiled) -> ValueResult:
    """The value's epochs on ``net`` (its value parameters are overwritten with ``job.weights``).

    ``loss_fn``: ``critic_loss`` as a ``Compiled``, kept between calls (compiling takes seconds)."""
    params = _load_weights(net, job.weights)
    opt = torch.optim.Adam(list(params.values()), **job.adam_group, fused=True)
    for k, s in job.adam_state.items():
        opt.state[params[k]] = {n: t.clone() for n, t in s.items()}
    net.train()
    total = torch.zeros(())
    tensors = {**job.inputs, "old_v": job.old_v, "ret": job.ret}
    for perm in job.perms:
        for mb in epoch_minibatches(tensors, job.counts, perm, job.minibatch_steps, job.minibatches, job.bucketed,
                                    job.bucket):
            loss = loss_fn(net, mb, mb["old_v"], mb["ret"], job.vf_clip)
            opt.zero_grad(set_to_none=True)
            (job.vf_coef * loss).backward()
            if job.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(list(params.values()), job.max_grad_norm)
            opt.step()
            total += loss.detach()
    net.eval()
    steps = len(job.perms) * job.minibatches
    return ValueResult(weights={k: p.detach().clone() for k, p in params.items()},
                       adam_state={k: {n: t.clone() for n, t in opt.state[p].items()} for k, p in params.items()},
                       mean_loss=float(total) / max(steps, 1))


def _load_weights(net, weights: dict[str, torch.Tensor]) -> dict[str, torch.nn.Parameter]:
    """Copy ``weights`` into ``net``'s value parameters; returns those parameters by name."""
    params = dict(value_parameters(net))
    with torch.no_grad():
        for k, w in weights.items():
            params[k].copy_(w)
    return params


def value_job(net, optimizer, batch, old_v, ret, perms, minibatches: int, cfg) -> ValueJob:
    """The job for the trainer's critic ``net`` (``cfg.critic`` local: the policy's network;
    global: the GlobalCritic) and its ``optimizer`` on one (padded) batch."""
    params = value_parameters(net)
    group = {k: v for k, v in optimizer.param_groups[0].items()
             if k in ("lr", "betas", "eps", "weight_decay", "amsgrad")}
    if cfg.critic == "global":
        inputs, counts, bucket = batch.global_tensors(), batch.global_counts, VEHICLE_BUCKET
    else:
        inputs = {"obs": batch.obs, "pos": batch.pos, "mask": batch.mask, "vf_graph": batch.vf_graph}
        counts, bucket = batch.counts, AV_BUCKET
    return ValueJob(
        critic=cfg.critic, weights={k: p.detach().clone() for k, p in params},
        adam_state={k: {n: t.clone() for n, t in optimizer.state[p].items()}
                    for k, p in params if p in optimizer.state},
        adam_group=group, inputs=inputs, counts=counts, bucketed=cfg.compile, bucket=bucket, old_v=old_v, ret=ret,
        perms=perms, minibatches=minibatches,
        minibatch_steps=cfg.minibatch_steps, vf_coef=cfg.vf_coef, vf_clip=cfg.vf_clip,
        max_grad_norm=cfg.max_grad_norm, compile=cfg.compile)


def apply_result(net, optimizer, result: ValueResult) -> None:
    """Put the updated value weights and their Adam state back into the trainer's net and optimiser."""
    params = _load_weights(net, result.weights)
    for k, s in result.adam_state.items():
        optimizer.state[params[k]] = s
