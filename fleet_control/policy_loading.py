"""Loading a checkpoint for a controller: everything that must hold before it may drive a car.

Used at start-up and for every live swap, so a refused checkpoint is refused for the same reasons
with the same message wherever it comes from.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from fleet_policy import ActionSpec, CheckpointError, Policy, load_checkpoint

# A fixed probe context: the AV itself plus three neighbours ahead and behind, in the feature
# ranges the merge produces (speeds/30, gaps/L in [0, 1]).
_PROBE_FEATURES = np.array([[0.4, 0.0, 0.05, 0.0, 0.05],
                            [0.3, 0.1, 0.02, -0.1, 0.1],
                            [0.5, -0.2, 0.5, 0.2, 0.01],
                            [0.0, 1.0, 1.0, 0.0, 1.0]], np.float32)
_PROBE_POSITIONS = np.array([400.0, 380.0, 450.0, 900.0])


def load_for_controller(path: str, feature_names: Iterable[str], accel_bounds: tuple[float, float]) -> Policy:
    """The validated Policy at ``path``; CheckpointError says why when it may not drive."""
    policy = load_checkpoint(path, expected_spec=list(feature_names),
                             expected_action=ActionSpec(*accel_bounds))
    if policy.config.obs_dim != _PROBE_FEATURES.shape[1]:
        raise CheckpointError(f"{path}: expects {policy.config.obs_dim} features, not {_PROBE_FEATURES.shape[1]}")
    accel = policy.act_one(_PROBE_FEATURES[0], _PROBE_POSITIONS[0], _PROBE_FEATURES[1:], _PROBE_POSITIONS[1:])
    if accel is not None and not math.isfinite(accel):
        raise CheckpointError(f"{path}: the policy gives a non-finite action ({accel}) on a test input")
    return policy
