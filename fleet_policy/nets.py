"""Build the network a :class:`PolicyConfig` describes."""

from __future__ import annotations

from .base import ActorCritic
from .config import ActionSpec, ObservationSpec, PolicyConfig


def build_net(config: PolicyConfig, obs_spec: ObservationSpec, action_spec: ActionSpec | None = None) -> ActorCritic:
    """``action_spec`` (default ``ActionSpec()``, as a Policy's): the bounds a ``tanh`` mean is squashed
    into; a copy whose weights are loaded afterwards takes them from the weights."""
    if config.arch == "attention":
        from .attention import AttentionActorCritic

        return AttentionActorCritic(config, obs_spec, action_spec)
    if config.arch == "mlp":
        from .mlp import MLPActorCritic

        return MLPActorCritic(config, obs_spec, action_spec)
    raise ValueError(f"unknown arch {config.arch!r}")
