"""The centralised critic (``--critic global``): V(s) from the global state of a step, in training only.

Centralised training, decentralised execution: the PPO update may use what no AV can know, the
whole road and the queues at its entrances (merge_scenario.global_state), as long as only the
critic does. The critic is this separate module, which the trainer keeps beside the policy's
network: the policy checkpoint does not hold it, and the actor's forward pass takes no global
input, so the deployed policy can neither read nor depend on it.

The network: ``GlobalEncoder`` (a shared per-vehicle MLP over the vehicle rows, pooled over the
real rows (the mask) by their mean and their maximum, concatenated with the scalars, then a layer),
then a linear layer to one number. Like the policy's value network it predicts in normalised units,
(V - value_shift) / value_scale, with the same PopArt step (fleet_policy.base.ActorCritic), so
``value()`` is in return units and the trainer moves the statistics exactly as it does for the
local critic. Every parameter is named
vf*, as the value network's are, so the value half of the update (``value_update``) treats both
critics alike.
"""

from __future__ import annotations

import torch
from torch import nn

from fleet_policy.base import ActorCritic
from merge_scenario.global_state import SCALARS, VEHICLE_COLUMNS

HIDDEN = 64


class GlobalEncoder(nn.Module):
    """A padded batch of global states to one vector each, (B, hidden): a shared per-vehicle MLP over
    the vehicle rows, pooled over the real rows by their mean and their maximum, joined with the
    scalars, then a layer. The critic's input stage, and the global-view actor's
    (training.global_view), which so sees exactly what the critic sees."""

    def __init__(self, hidden: int = HIDDEN):
        super().__init__()
        self.rows = nn.Sequential(nn.Linear(len(VEHICLE_COLUMNS), hidden), nn.ReLU(),
                                  nn.Linear(hidden, hidden), nn.ReLU())
        self.mlp = nn.Sequential(nn.Linear(2 * hidden + len(SCALARS), hidden), nn.ReLU())

    def forward(self, vehicles: torch.Tensor, mask: torch.Tensor, scalars: torch.Tensor) -> torch.Tensor:
        """``vehicles`` (B, M, len(VEHICLE_COLUMNS)), ``mask`` (B, M) True for real rows, ``scalars``
        (B, len(SCALARS))."""
        h = self.rows(vehicles)  # B,M,hidden, >= 0 (ReLU)
        if h.shape[1] == 0:
            mean = peak = h.new_zeros(h.shape[0], h.shape[2])
        else:
            real = mask[..., None]
            h = h.masked_fill(~real, 0.0)  # a padded row adds nothing to the sum and, as h >= 0, nothing to the max
            mean = h.sum(1) / real.sum(1).clamp(min=1)
            peak = h.max(1).values
        return self.mlp(torch.cat([mean, peak, scalars], -1))


class GlobalCritic(nn.Module):
    """V(s) of a padded batch of global states: ``vehicles`` (B, M, len(VEHICLE_COLUMNS)), ``mask``
    (B, M) True for real rows, ``scalars`` (B, len(SCALARS))."""

    def __init__(self, hidden: int = HIDDEN):
        super().__init__()
        self.vf_encoder = GlobalEncoder(hidden)
        self.vf_head = nn.Linear(hidden, 1)
        nn.init.orthogonal_(self.vf_head.weight, gain=1.0)
        nn.init.zeros_(self.vf_head.bias)
        self.register_buffer("value_shift", torch.zeros((), dtype=torch.float32))
        self.register_buffer("value_scale", torch.ones((), dtype=torch.float32))

    # the policy's value networks' PopArt statistics and step, the same functions
    set_value_normalisation = ActorCritic.set_value_normalisation
    _value_out = ActorCritic._value_out

    def value_head(self) -> nn.Linear:
        return self.vf_head

    def value(self, vehicles: torch.Tensor, mask: torch.Tensor, scalars: torch.Tensor,
              normalised: bool = False) -> torch.Tensor:
        """State value, shape (B,); ``normalised``: the network's raw output (V - shift) / scale."""
        return self._value_out(self.vf_head(self.vf_encoder(vehicles, mask, scalars))[..., 0], normalised)


def build_critic(seed: int) -> GlobalCritic:
    """A fresh critic, its initial weights a function of ``seed`` (the torch RNG left as it was)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return GlobalCritic()


def global_values(critic: GlobalCritic, mb: dict) -> torch.Tensor:
    """V(s) of a minibatch's steps from their global states, in return units."""
    return critic.value(mb["global_vehicles"], mb["global_mask"], mb["global_scalars"])
