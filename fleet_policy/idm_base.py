"""The base of the ``idm`` action mean: IDM's acceleration from an AV's own raw features, clipped to the
action bounds, so that the network's output is a residual on the humans' driver model and a fresh policy
drives like the bounded IDM (fleet_control.classical, ``bounded-idm``) from its first step.

The parameters travel with the weights as one buffer, ``idm_base`` (``IDM_PARAMS`` order), which the
trainer fills from the scenario (``ActorCritic.set_idm_base``); a policy whose buffer was never filled
holds NaN and refuses to be saved or loaded. The speed scale and the gap scale turn the features back
into m/s and metres (merge_scenario.observation: speed / 30, gap / L).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TypeVar

import numpy as np
import torch

from .config import ConfigError

IDM_PARAMS = ("v0", "T", "s0", "a", "b", "delta", "speed_scale", "gap_scale", "low", "high")
IDM_FEATURES = ("speed", "lead_speed_diff", "lead_gap")
GAP_FLOOR = 0.1  # m: the smallest gap the s*/s term divides by (the bounded IDM's too)


def feature_indices(feature_names: Sequence[str]) -> tuple[int, int, int]:
    """Where speed, lead_speed_diff and lead_gap are among a policy's features (ConfigError: missing)."""
    missing = [n for n in IDM_FEATURES if n not in feature_names]
    if missing:
        raise ConfigError(f"the 'idm' action mean reads {', '.join(IDM_FEATURES)}; the observation lacks "
                         f"{', '.join(missing)}")
    return tuple(list(feature_names).index(n) for n in IDM_FEATURES)  # type: ignore[return-value]


# A float, a numpy array or a tensor: the formula is the same arithmetic on each.
Values = TypeVar("Values", float, np.ndarray, torch.Tensor)


def idm(v: Values, closing: Values, gap: Values, v0: Values, T: Values, s0: Values, a: Values, b: Values,
        delta: Values, positive: Callable[[Values], Values]) -> Values:
    """IDM's acceleration (Treiber et al. 2000), one formula for floats, numpy arrays and tensors:
    a (1 - (v/v0)^delta - (s*/gap)^2), s* = s0 + max(0, v T + v closing / (2 sqrt(a b))), with
    ``closing`` = v - v_lead and ``positive`` max(x, 0) in the arrays' own library."""
    s_star = s0 + positive(v * T + v * closing / (2.0 * (a * b) ** 0.5))
    return a * (1.0 - (v / v0) ** delta - (s_star / gap) ** 2)


def idm_torch(obs: torch.Tensor, p: torch.Tensor, idx: tuple[int, int, int]) -> torch.Tensor:
    """(..., N) accelerations within the bounds, from raw features (..., N, D) and the ``idm_base`` buffer ``p``."""
    v0, t, s0, a, b, delta, speed_scale, gap_scale, low, high = p.unbind()
    v = obs[..., idx[0]] * speed_scale
    closing = -obs[..., idx[1]] * speed_scale
    gap = (obs[..., idx[2]] * gap_scale).clamp(min=GAP_FLOOR)
    acc = idm(v, closing, gap, v0, t, s0, a, b, delta, lambda x: x.clamp(min=0.0))
    return torch.minimum(torch.maximum(acc, low), high)


def idm_numpy(obs: np.ndarray, p: np.ndarray, idx: tuple[int, int, int]) -> np.ndarray:
    """``idm_torch`` in numpy (the controller node's forward pass), float32."""
    v0, t, s0, a, b, delta, speed_scale, gap_scale, low, high = p
    v = obs[..., idx[0]] * speed_scale
    closing = -obs[..., idx[1]] * speed_scale
    gap = np.maximum(obs[..., idx[2]] * gap_scale, np.float32(GAP_FLOOR))
    acc = idm(v, closing, gap, v0, t, s0, a, b, delta, lambda x: np.maximum(x, np.float32(0)))
    return np.minimum(np.maximum(acc, low), high).astype(np.float32)
