"""Build the network a :class:`PolicyConfig` describes."""

from __future__ import annotations

from .base import ActorCritic
from .config import ObservationSpec, PolicyConfig


def build_net(config: PolicyConfig, obs_spec: ObservationSpec) -> ActorCritic:
    if config.arch == "attention":
        from .attention import AttentionActorCritic

        return AttentionActorCritic(config, obs_spec)
    if config.arch == "mlp":
        from .mlp import MLPActorCritic

        return MLPActorCritic(config, obs_spec)
    raise ValueError(f"unknown arch {config.arch!r}")
