"""Build the network a :class:`PolicyConfig` describes."""

from __future__ import annotations

from collections.abc import Callable

from .base import ActorCritic
from .config import IN_PROCESS_ONLY, ActionSpec, ConfigError, ObservationSpec, PolicyConfig

# What makes a network from its architecture (build_net, or the trainer's, which also makes a global-view one).
BuildNet = Callable[[PolicyConfig, ObservationSpec, "ActionSpec | None"], ActorCritic]


def build_net(config: PolicyConfig, obs_spec: ObservationSpec, action_spec: ActionSpec | None = None) -> ActorCritic:
    """``action_spec`` (default ``ActionSpec()``, as a Policy's): the bounds a ``tanh`` mean is squashed
    into; a copy whose weights are loaded afterwards takes them from the weights. A global-view
    config is refused (ConfigError): that network reads the whole road and lives in training, which
    passes its own builder (training.global_view.build_policy_net) wherever it builds or loads one."""
    if config.view != "local":
        raise ConfigError(IN_PROCESS_ONLY)
    if config.arch == "attention":
        from .attention import AttentionActorCritic

        return AttentionActorCritic(config, obs_spec, action_spec)
    if config.arch == "mlp":
        from .mlp import MLPActorCritic

        return MLPActorCritic(config, obs_spec, action_spec)
    raise ValueError(f"unknown arch {config.arch!r}")
