"""What both policy networks share: input normalisation, masks, and the output they return."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from . import idm_base
from .config import ActionSpec, ObservationSpec, PolicyConfig
from .tokens import AV

# What ``ActorCritic.graph`` returns for the attention network: edge classes and context mask, each (B, N, N).
Graph = tuple[torch.Tensor, torch.Tensor]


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

    def __init__(self, config: PolicyConfig, obs_spec: ObservationSpec, action_spec: ActionSpec | None = None):
        super().__init__()
        if obs_spec.dim != config.obs_dim:
            raise ValueError(f"observation spec has {obs_spec.dim} features, config expects {config.obs_dim}")
        self.config = config
        self.register_buffer("obs_shift", torch.tensor(obs_spec.shift, dtype=torch.float32))
        self.register_buffer("obs_scale", torch.tensor(obs_spec.scale, dtype=torch.float32))
        if config.action_mean == "tanh":
            # The bounds the mean is squashed into travel with the weights, as the normalisation does: a
            # rollout worker's copy (built from the config, then loaded) and a checkpoint get them with
            # the weights. A linear policy has none, so its tensors are those it always had.
            action_spec = action_spec or ActionSpec()
            self.register_buffer("action_low", torch.tensor(action_spec.low, dtype=torch.float32))
            self.register_buffer("action_high", torch.tensor(action_spec.high, dtype=torch.float32))
        if config.action_mean == "idm":
            # IDM's parameters and the features' scales travel with the weights; NaN until the trainer
            # fills them from its scenario (set_idm_base), and a policy left so is refused on save and load.
            self.idm_features = idm_base.feature_indices(obs_spec.feature_names)
            self.register_buffer("idm_base", torch.full((len(idm_base.IDM_PARAMS),), float("nan")))
        # The value network predicts (V - value_shift) / value_scale; the trainer keeps these at
        # running statistics of the returns (PopArt), so value() is always in return units.
        self.register_buffer("value_shift", torch.zeros((), dtype=torch.float32))
        self.register_buffer("value_scale", torch.ones((), dtype=torch.float32))

    # -- helpers -----------------------------------------------------------------------------
    def normalise(self, obs: torch.Tensor) -> torch.Tensor:
        """The network's view of its token rows: the features normalised by the observation spec, a
        token's type (fleet_policy.tokens) as it is."""
        if self.config.hears == "avs":
            return (obs - self.obs_shift) / self.obs_scale
        d = self.config.obs_dim
        return torch.cat([(obs[..., :d] - self.obs_shift) / self.obs_scale, obs[..., d:]], -1)

    def controls(self, obs: torch.Tensor, agent_mask: torch.Tensor) -> torch.Tensor:
        """The rows the policy acts for: the real ones, and of those only AVs (never a ramp token)."""
        if self.config.hears == "avs":
            return agent_mask
        return agent_mask & (obs[..., -1] == AV)

    def action_mean(self, raw: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """The Gaussian's mean from the network's mean output (``PolicyConfig.action_mean``); ``obs``
        the raw token rows of those agents (read by 'idm' only)."""
        if self.config.action_mean == "linear":
            return raw
        if self.config.action_mean == "idm":
            return idm_base.idm_torch(obs, self.idm_base, self.idm_features) + raw
        mid, half = (self.action_high + self.action_low) / 2, (self.action_high - self.action_low) / 2
        return mid + half * torch.tanh((raw - mid) / half)

    @torch.no_grad()
    def set_idm_base(self, **params: float) -> None:
        """Fill the 'idm' mean's parameters (every name of ``idm_base.IDM_PARAMS``)."""
        if set(params) != set(idm_base.IDM_PARAMS):
            raise ValueError(f"set_idm_base takes {', '.join(idm_base.IDM_PARAMS)}, got {', '.join(sorted(params))}")
        self.idm_base.copy_(torch.tensor([float(params[k]) for k in idm_base.IDM_PARAMS]))

    @staticmethod
    def default_mask(obs: torch.Tensor, agent_mask: torch.Tensor | None) -> torch.Tensor:
        if agent_mask is None:
            return torch.ones(obs.shape[:2], dtype=torch.bool, device=obs.device)
        return agent_mask.to(torch.bool)

    def check_inputs(self, obs: torch.Tensor, positions: torch.Tensor) -> None:
        if obs.dim() != 3 or obs.shape[-1] != self.config.input_dim:
            raise ValueError(f"obs must be (B, N, {self.config.input_dim}), got {tuple(obs.shape)}")
        if positions.shape != obs.shape[:2]:
            raise ValueError(f"positions must be {tuple(obs.shape[:2])}, got {tuple(positions.shape)}")

    # -- interface ---------------------------------------------------------------------------
    def forward(self, obs: torch.Tensor, positions: torch.Tensor,  # pragma: no cover
                agent_mask: torch.Tensor | None = None, edge_mask: torch.Tensor | None = None,
                graph: Graph | None = None) -> PolicyOutput:
        raise NotImplementedError

    def value(self, obs: torch.Tensor, positions: torch.Tensor,  # pragma: no cover
              agent_mask: torch.Tensor | None = None, graph: Graph | None = None,
              normalised: bool = False) -> torch.Tensor:
        """State value, shape (B,); ``normalised``: the network's raw output (V - shift) / scale."""
        raise NotImplementedError

    def value_head(self) -> nn.Linear:
        """The last linear layer of the value network (rescaled by the trainer's PopArt step)."""
        raise NotImplementedError  # pragma: no cover

    def _value_out(self, raw: torch.Tensor, normalised: bool) -> torch.Tensor:
        return raw if normalised else self.value_shift + self.value_scale * raw

    @torch.no_grad()
    def set_value_normalisation(self, shift: float, scale: float, preserve: bool = True) -> None:
        """Change the value statistics while keeping value() unchanged (PopArt, van Hasselt et al.
        2016); ``preserve=False`` only sets them (for a fresh network, whose outputs mean nothing)."""
        if preserve:
            head = self.value_head()
            old_shift, old_scale = float(self.value_shift), float(self.value_scale)
            head.weight.mul_(old_scale / scale)
            head.bias.mul_(old_scale).add_(old_shift - shift).div_(scale)
        self.value_shift.fill_(shift)
        self.value_scale.fill_(scale)

    def graph(self, positions: torch.Tensor, agent_mask: torch.Tensor,
              edge_mask: torch.Tensor | None = None) -> Graph | None:
        """Weight-independent per-batch structure to pass back as ``graph=`` (None: nothing to cache)."""
        return None

    def forward_one(self, obs: torch.Tensor, positions: torch.Tensor) -> PolicyOutput:
        """Agent 0's output from its own context: ``obs`` (N, obs_dim), ``positions`` (N,).

        Row 0 is the query vehicle, the other rows the neighbours it heard. Returns scalars
        (0-dim tensors). Equals row 0 of :meth:`forward` on the same set.
        """
        out = self.forward(obs[None], positions[None])
        return PolicyOutput(out.mean[0, 0], out.log_var[0, 0], out.controlled[0, 0])
