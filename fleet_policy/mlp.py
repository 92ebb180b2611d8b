"""Flow's centralised MLP baseline.

The observations of the first ``num_rl`` AVs, ordered closest to the exit first, are
concatenated into one fixed vector (zero-padded when fewer AVs are present, truncated when more);
a tanh MLP maps it to a Gaussian mean and log-variance for each of the ``num_rl`` slots. AVs
beyond ``num_rl`` get no action (``controlled`` False): the caller leaves them to SUMO's IDM.
The value function is a separate tanh MLP on the same vector.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .base import ActorCritic, Graph, PolicyOutput
from .config import ActionSpec, ObservationSpec, PolicyConfig
from .distributions import LOG_VAR_MAX, LOG_VAR_MIN


def _mlp(sizes: list[int], out_gain: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        lin = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        nn.init.orthogonal_(lin.weight, gain=out_gain if last else math.sqrt(2))
        nn.init.zeros_(lin.bias)
        layers.append(lin)
        if not last:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class MLPActorCritic(ActorCritic):
    def __init__(self, config: PolicyConfig, obs_spec: ObservationSpec, action_spec: ActionSpec | None = None):
        if config.arch != "mlp":
            raise ValueError(f"MLPActorCritic needs arch 'mlp', got {config.arch!r}")
        super().__init__(config, obs_spec, action_spec)
        n_in = config.num_rl * config.obs_dim
        self.pi = _mlp([n_in, *config.mlp_hidden, 2 * config.num_rl], out_gain=0.01)
        self.vf = _mlp([n_in, *config.mlp_hidden, 1], out_gain=1.0)

    def slots(self, obs: torch.Tensor, positions: torch.Tensor,
              agent_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The fixed input vector (B, num_rl*obs_dim) and each agent's rank (B, N), closest first."""
        b, n, d = obs.shape
        key = torch.where(agent_mask, positions.to(torch.float64), torch.full((), math.inf, dtype=torch.float64))
        order = torch.argsort(key, dim=1, stable=True)  # order[b, s] = agent in slot s
        rank = torch.argsort(order, dim=1)  # inverse permutation
        x = torch.gather(self.normalise(obs), 1, order[..., None].expand(b, n, d))
        x = x * torch.gather(agent_mask, 1, order)[..., None].to(x.dtype)
        r = self.config.num_rl
        x = torch.cat([x, x.new_zeros(b, r - n, d)], dim=1) if n < r else x[:, :r]
        return x.reshape(b, r * d), rank

    def forward(self, obs: torch.Tensor, positions: torch.Tensor, agent_mask: torch.Tensor | None = None,
                edge_mask: torch.Tensor | None = None, graph: Graph | None = None) -> PolicyOutput:
        """``edge_mask`` and ``graph`` are ignored: the centralised baseline sees every AV it controls."""
        self.check_inputs(obs, positions)
        agent_mask = self.default_mask(obs, agent_mask)
        b, n, _ = obs.shape
        r = self.config.num_rl
        x, rank = self.slots(obs, positions, agent_mask)
        out = self.pi(x).view(b, r, 2)
        if n > r:
            out = torch.cat([out, out.new_zeros(b, n - r, 2)], dim=1)
        per_agent = torch.gather(out, 1, rank[..., None].expand(b, n, 2))
        controlled = agent_mask & (rank < r)
        zero = torch.zeros((), dtype=out.dtype, device=out.device)
        mean = torch.where(controlled, self.action_mean(per_agent[..., 0], obs), zero)
        log_var = torch.where(controlled, per_agent[..., 1].clamp(LOG_VAR_MIN, LOG_VAR_MAX), zero)
        return PolicyOutput(mean, log_var, controlled)

    def value_head(self) -> nn.Linear:
        return self.vf[-1]

    def value(self, obs: torch.Tensor, positions: torch.Tensor, agent_mask: torch.Tensor | None = None,
              graph: Graph | None = None, normalised: bool = False) -> torch.Tensor:
        self.check_inputs(obs, positions)
        agent_mask = self.default_mask(obs, agent_mask)
        x, _ = self.slots(obs, positions, agent_mask)
        return self._value_out(self.vf(x)[..., 0], normalised)
