"""What both policy networks share: input normalisation, masks, and the output they return."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from .config import ObservationSpec, PolicyConfig


class PolicyOutput(NamedTuple):
    """Per-agent Gaussian parameters, shape (B, N), and which agents the policy controls.

    ``controlled`` is False for padding and, for the MLP baseline, for AVs beyond ``num_rl``
    (left to IDM). ``mean`` and ``log_var`` are 0 where ``controlled`` is False.
    """

    mean: torch.Tensor
    log_var: torch.Tensor
    controlled: torch.Tensor


class ActorCritic(nn.Module):
    """Base class: a policy network and its value network over a padded batch of AV sets.

    Inputs everywhere: ``obs`` (B, N, obs_dim) raw features in the spec's order, ``positions``
    (B, N) distances to the exit (m), ``agent_mask`` (B, N) True for real agents (default: all),
    ``edge_mask`` (B, N, N) True for kept edges (default: all; attention only).
    """

    def __init__(self, config: PolicyConfig, obs_spec: ObservationSpec):
        super().__init__()
        if obs_spec.dim != config.obs_dim:
            raise ValueError(f"observation spec has {obs_spec.dim} features, config expects {config.obs_dim}")
        self.config = config
        self.register_buffer("obs_shift", torch.tensor(obs_spec.shift, dtype=torch.float32))
        self.register_buffer("obs_scale", torch.tensor(obs_spec.scale, dtype=torch.float32))

    # -- helpers -----------------------------------------------------------------------------
    def normalise(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_shift) / self.obs_scale

    @staticmethod
    def default_mask(obs: torch.Tensor, agent_mask: torch.Tensor | None) -> torch.Tensor:
        if agent_mask is None:
            return torch.ones(obs.shape[:2], dtype=torch.bool, device=obs.device)
        return agent_mask.to(torch.bool)

    def check_inputs(self, obs: torch.Tensor, positions: torch.Tensor) -> None:
        if obs.dim() != 3 or obs.shape[-1] != self.config.obs_dim:
            raise ValueError(f"obs must be (B, N, {self.config.obs_dim}), got {tuple(obs.shape)}")
        if positions.shape != obs.shape[:2]:
            raise ValueError(f"positions must be {tuple(obs.shape[:2])}, got {tuple(positions.shape)}")

    # -- interface ---------------------------------------------------------------------------
    def forward(self, obs, positions, agent_mask=None, edge_mask=None) -> PolicyOutput:  # pragma: no cover
        raise NotImplementedError

    def value(self, obs, positions, agent_mask=None) -> torch.Tensor:  # pragma: no cover
        """State value, shape (B,)."""
        raise NotImplementedError

    def forward_one(self, obs: torch.Tensor, positions: torch.Tensor) -> PolicyOutput:
        """Agent 0's output from its own context: ``obs`` (N, obs_dim), ``positions`` (N,).

        Row 0 is the query vehicle, the other rows the neighbours it heard. Returns scalars
        (0-dim tensors). Equals row 0 of :meth:`forward` on the same set.
        """
        out = self.forward(obs[None], positions[None])
        return PolicyOutput(out.mean[0, 0], out.log_var[0, 0], out.controlled[0, 0])
