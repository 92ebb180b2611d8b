"""The token set an AV attends over: the AVs it hears and, for a policy that hears the roadside unit
(``PolicyConfig.hears`` 'avs+roadside'), the ramp vehicles the unit at the merge sees.

A token is one row of the network's input: the observation's features in the spec's order and, under
'avs+roadside', the token's type (``AV`` 0, ``RAMP`` 1), so the network tells a ramp vehicle from an
AV. A ramp token is a key and a value of the attention, ranked among the AVs by its position for the
edge classes like any neighbour, but it is never controlled: the network gives it no action
(``controlled`` False, so no log-probability either). The AVs' rows come first, then the ramp's, so
an AV's own row stays row 0 in a single vehicle's call.

Under 'avs' (the paper's configuration) nothing else is heard: ``token_rows`` leaves ramp rows out,
and the rows are the features as they come.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from .config import PolicyConfig

AV, RAMP = 0.0, 1.0  # the type input of a token (its last column under 'avs+roadside')


def token_rows(config: PolicyConfig, features: ArrayLike, positions: ArrayLike, ramp_features: ArrayLike | None = None,
               ramp_positions: ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The network's rows (float32, ``config.input_dim`` wide) and positions (float64) for AVs with
    ``features`` (N, obs_dim) at ``positions`` (N,) and the ramp vehicles with ``ramp_features``
    (M, obs_dim) at ``ramp_positions`` (M,), which only an 'avs+roadside' policy hears."""
    d = config.obs_dim
    features = np.asarray(features, np.float32).reshape(-1, d)
    positions = np.asarray(positions, np.float64).reshape(-1)
    if config.hears == "avs":
        return features, positions
    ramp = np.zeros((0, d), np.float32) if ramp_features is None else np.asarray(ramp_features, np.float32)
    ramp_pos = np.zeros(0) if ramp_positions is None else ramp_positions
    return with_ramp(features, positions, ramp.reshape(-1, d), ramp_pos)


def with_ramp(features: np.ndarray, positions: np.ndarray, ramp_features: np.ndarray,
              ramp_positions: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """An 'avs+roadside' token set: the AVs' rows (N, obs_dim), then the ramp's (M, obs_dim), each with
    its type; positions (N + M,)."""
    ramp_positions = np.asarray(ramp_positions, np.float64).reshape(-1)
    if len(ramp_features) != len(ramp_positions):
        raise ValueError(f"{len(ramp_features)} ramp rows but {len(ramp_positions)} positions")
    kinds = np.concatenate([np.full(len(features), AV, np.float32), np.full(len(ramp_features), RAMP, np.float32)])
    rows = np.concatenate([np.concatenate([features, ramp_features]).astype(np.float32, copy=False), kinds[:, None]], 1)
    return rows, np.concatenate([positions, ramp_positions])


def av_rows(config: PolicyConfig, rows: np.ndarray) -> np.ndarray:
    """Which of a token set's rows (N, input_dim) are AVs: the rows a policy may control."""
    if config.hears == "avs":
        return np.ones(len(rows), bool)
    return rows[:, -1] == AV
