"""Diagonal Gaussian over the AVs' accelerations, with the joint taken over the AVs present.

The policy's probability for a step is the product over the AVs it controls, so the joint
log-probability, entropy and KL of a step are *sums over the agents* that are present.
All functions take per-agent tensors of shape (..., N) and a boolean mask of the same shape.
"""

from __future__ import annotations

import math

import torch

LOG_2PI = math.log(2.0 * math.pi)
# The network's log-variance is clamped to this range (std between 0.0067 and 7.4).
LOG_VAR_MIN = -10.0
LOG_VAR_MAX = 4.0


def log_prob(actions: torch.Tensor, mean: torch.Tensor, log_var: torch.Tensor) -> torch.Tensor:
    """Per-agent log-density of ``actions`` (unclipped samples) under N(mean, exp(log_var))."""
    return -0.5 * (LOG_2PI + log_var + (actions - mean) ** 2 * torch.exp(-log_var))


def entropy(log_var: torch.Tensor) -> torch.Tensor:
    """Per-agent differential entropy."""
    return 0.5 * (LOG_2PI + 1.0 + log_var)


def kl(mean_p: torch.Tensor, log_var_p: torch.Tensor, mean_q: torch.Tensor, log_var_q: torch.Tensor) -> torch.Tensor:
    """Per-agent KL(p || q) between Gaussians."""
    return 0.5 * (log_var_q - log_var_p + (torch.exp(log_var_p) + (mean_p - mean_q) ** 2) * torch.exp(-log_var_q) - 1.0)


def masked_sum(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Sum over the last (agent) axis of the entries where ``mask`` is True (safe if x is inf/NaN elsewhere)."""
    return torch.where(mask, x, torch.zeros((), dtype=x.dtype, device=x.device)).sum(-1)


def joint_log_prob(actions: torch.Tensor, mean: torch.Tensor, log_var: torch.Tensor,
                   mask: torch.Tensor) -> torch.Tensor:
    return masked_sum(log_prob(actions, mean, log_var), mask)


def joint_entropy(log_var: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return masked_sum(entropy(log_var), mask)


def joint_kl(mean_p: torch.Tensor, log_var_p: torch.Tensor, mean_q: torch.Tensor, log_var_q: torch.Tensor,
             mask: torch.Tensor) -> torch.Tensor:
    return masked_sum(kl(mean_p, log_var_p, mean_q, log_var_q), mask)


def sample(mean: torch.Tensor, log_var: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """Unclipped samples; pass a seeded ``generator`` for reproducible draws."""
    noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
    return mean + torch.exp(0.5 * log_var) * noise
