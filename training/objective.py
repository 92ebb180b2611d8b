"""The PPO objective's terms, each as the paper or CleanRL names it: GAE, the clipped surrogate
(one joint ratio per step or one per AV, ``--ratio``), the adaptive KL coefficient's rule, and the
policy's half of the loss on one minibatch (``ppo.ppo_epochs`` runs it; the value's half is
``value_update.critic_loss``)."""

from __future__ import annotations

import numpy as np
import torch

from fleet_policy import distributions as D

from .global_view import batch_global_input


def compute_gae(rewards: np.ndarray, values: np.ndarray, bootstrap: float, gamma: float, lam: float):
    """Advantages and returns of one episode: A_t = sum_l (gamma*lam)^l delta_{t+l}."""
    T = len(rewards)
    adv = np.zeros(T, np.float64)
    last = 0.0
    for t in reversed(range(T)):
        next_v = values[t + 1] if t + 1 < T else bootstrap
        delta = rewards[t] + gamma * next_v - values[t]
        last = delta + gamma * lam * last
        adv[t] = last
    return adv, adv + values


def clipped_surrogate_loss(ratio: torch.Tensor, adv: torch.Tensor, clip: float) -> torch.Tensor:
    """L_clip = -E[min(r A, clip(r, 1-eps, 1+eps) A)]."""
    return -torch.min(ratio * adv, torch.clamp(ratio, 1 - clip, 1 + clip) * adv).mean()


def joint_surrogate(new_logp_i: torch.Tensor, old_logp: torch.Tensor, ctl: torch.Tensor, adv: torch.Tensor,
                    clip: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``--ratio joint``: one ratio per step, exp of the sum over its controlled AVs of their log-ratios
    (``old_logp``: the step's joint old log-probability). Returns L_clip, approx_kl and clipfrac (per step)."""
    logratio = D.masked_sum(new_logp_i, ctl) - old_logp
    ratio = logratio.exp()
    pg_loss = clipped_surrogate_loss(ratio, adv, clip)
    with torch.no_grad():
        approx_kl = ((ratio - 1) - logratio).mean()
        clipfrac = ((ratio - 1).abs() > clip).float().mean()
    return pg_loss, approx_kl, clipfrac


def per_agent_surrogate(new_logp_i: torch.Tensor, old_logp_i: torch.Tensor, ctl: torch.Tensor, adv: torch.Tensor,
                        clip: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``--ratio per-agent`` (MAPPO): each controlled AV's own ratio r_i = exp(log pi_new_i - log pi_old_i),
    clipped on its own, with its step's shared advantage A:

        L_clip = -sum_{t, i controlled} min(r_ti A_t, clip(r_ti, 1-eps, 1+eps) A_t) / (controlled (t, i) pairs)

    The mean is over the minibatch's AV decisions, every one weighing the same, so a step weighs by
    its number of controlled AVs, as its joint log-ratio (a sum over them) does: at r = 1 the gradient
    points where the joint ratio's does (it is that gradient over the minibatch's mean AV count), and
    the two differ in where the clip acts, each AV at eps rather than the step's whole sum. A mean per
    step instead would weigh an AV of a crowded step less than one alone. Entropy and KL stay sums over
    the step's AVs, so against the joint ratio they weigh the mean AV count more (the adaptive KL
    coefficient follows the KL itself). Masked AVs (padding, MLP slots beyond num_rl) count nowhere.
    Returns L_clip, approx_kl and clipfrac, both per AV decision."""
    logratio = torch.where(ctl, new_logp_i - old_logp_i, torch.zeros((), dtype=new_logp_i.dtype))
    ratio = logratio.exp()
    a = adv[:, None]
    surrogate = torch.min(ratio * a, torch.clamp(ratio, 1 - clip, 1 + clip) * a)
    decisions = ctl.sum().clamp(min=1)
    pg_loss = -D.masked_sum(surrogate, ctl).sum() / decisions
    with torch.no_grad():
        approx_kl = D.masked_sum((ratio - 1) - logratio, ctl).sum() / decisions
        clipfrac = D.masked_sum(((ratio - 1).abs() > clip).to(ratio.dtype), ctl).sum() / decisions
    return pg_loss, approx_kl, clipfrac


def update_kl_coef(kl_coef: float, kl: float, target: float) -> float:
    if kl > 2.0 * target:
        return kl_coef * 1.5
    if kl < 0.5 * target:
        return kl_coef * 0.5
    return kl_coef


def policy_loss(net, mb: dict, old_logp, old_mean, old_lv, adv, kl_coef, clip_coef: float, ent_coef: float,
                ratio: str = "joint"):
    """The policy's half of the PPO objective on one minibatch: L_pi = L_clip - ent_coef * H + kl_coef * KL;
    returns (loss, stats). Per step, the entropy and KL are sums over the AVs the policy controls, and
    so is the log-ratio under ``ratio`` 'joint' ('per-agent': ``per_agent_surrogate``); the mean is
    over steps. ``ratio`` is a Python string, fixed for a run: compiled, each value is its own graph.
    A global-view policy (``--view global``) also reads the minibatch's global states.
    The value's half, vf_coef * L_V, is ``value_update.critic_loss``."""
    view = {"global_state": batch_global_input(mb)} if net.config.view == "global" else {}
    out = net(mb["obs"], mb["pos"], mb["mask"], mb["edges"], graph=mb["pi_graph"], **view)
    new_logp_i = D.log_prob(mb["actions"], out.mean, out.log_var)  # per AV
    if ratio == "joint":
        pg_loss, approx_kl, clipfrac = joint_surrogate(new_logp_i, old_logp, mb["ctl"], adv, clip_coef)
    else:
        old_logp_i = D.log_prob(mb["actions"], old_mean, old_lv)  # the Gaussians the workers sampled from
        pg_loss, approx_kl, clipfrac = per_agent_surrogate(new_logp_i, old_logp_i, mb["ctl"], adv, clip_coef)
    entropy = D.joint_entropy(out.log_var, mb["ctl"]).mean()
    kl = D.joint_kl(old_mean, old_lv, out.mean, out.log_var, mb["ctl"]).mean()
    loss = pg_loss - ent_coef * entropy + kl_coef * kl
    return loss, torch.stack([pg_loss.detach(), entropy.detach(), kl.detach(), approx_kl, clipfrac])


POLICY_STATS = ("policy_loss", "entropy", "kl", "approx_kl", "clipfrac")
