"""One episode as the trainer learns from it: what rollouts record and the batch is made of."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class Trajectory:
    episode: int
    seed: int
    counts: np.ndarray          # int32 (T,): AVs present at each step
    obs: np.ndarray             # float32 (S, D): all AV rows of all steps, S = counts.sum()
    pos: np.ndarray             # float64 (S,)
    actions: np.ndarray         # float32 (S,): unclipped samples (0 where not controlled)
    means: np.ndarray           # float32 (S,): the policy's mean for each sample (0 where not controlled)
    log_vars: np.ndarray        # float32 (S,): and its log-variance
    controlled: np.ndarray      # bool (S,)
    rewards: np.ndarray         # float64 (T,)
    edges: np.ndarray | None    # bool (sum counts**2,): kept edges per step, row-major; None without dropout
    terminated: bool            # ended by a collision: no bootstrap
    final_obs: np.ndarray       # float32 (Nf, D): the state after the last step (for bootstrapping)
    final_pos: np.ndarray       # float64 (Nf,)
    metrics: dict[str, Any]
    env_s: float = 0.0          # seconds in env.reset/step/observations
    policy_s: float = 0.0       # seconds in the policy
    worker: int = -1
    # the global states (merge_scenario.global_state), recorded for --critic global only
    global_counts: np.ndarray | None = None    # int32 (T,): vehicle rows at each step
    global_vehicles: np.ndarray | None = None  # float32 (G, C): all vehicle rows of all steps, G = global_counts.sum()
    global_scalars: np.ndarray | None = None   # float32 (T, K)
    final_global: Any = None                   # GlobalState after the last step (for bootstrapping), or None

    @property
    def steps(self) -> int:
        return len(self.counts)
