"""A tiny stand-in for the merge scenario, with the same interface, for fast learning tests.

``ToyRoad``: AVs enter a single-lane road of ``length`` metres at random times and speeds and
leave at its end. Each control step (1 s) every AV's acceleration (clipped to +-1.5 m/s^2)
changes its speed; the shared reward is the mean over AVs of ``max(1 - |v - target| / target, 0)``
(0 on an empty road). Features are the merge scenario's five, computed the same way (leader and
follower along the road, no-leader/no-follower conventions), so the policy code is exercised
unchanged. Vehicles do not interact: a policy that drives every AV to the target speed scores
close to the maximum, a random one far below it. Pure numpy, thousands of steps per second.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FEATURE_NAMES = ("speed", "lead_speed_diff", "lead_gap", "follow_speed_diff", "follow_gap")
ACCEL_BOUNDS = (-1.5, 1.5)


@dataclass(frozen=True)
class ToyObservation:
    veh_id: str
    features: np.ndarray
    position: float
    speed: float


@dataclass(frozen=True)
class ToyStep:
    reward: float
    collided: bool
    done: bool


class ToyRoad:
    name = "toy"

    def __init__(self, horizon: int = 60, length: float = 400.0, target: float = 12.0, spawn_prob: float = 0.25,
                 max_avs: int = 6, num_rl: int = 3):
        self.horizon, self.length, self.target = horizon, length, target
        self.spawn_prob, self.max_avs, self.num_rl = spawn_prob, max_avs, num_rl
        self.rng = np.random.default_rng(0)
        self._t = 0
        self._next = 0
        self._pos: dict[str, float] = {}
        self._v: dict[str, float] = {}
        self._speed_sum = 0.0
        self._veh_steps = 0
        self._return = 0.0
        self._arrivals = 0
        self._max_avs = 0
        self._seed = 0

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self._seed = seed
        self._t = 0
        self._next = 0
        self._pos, self._v = {}, {}
        self._speed_sum, self._veh_steps, self._return, self._arrivals, self._max_avs = 0.0, 0, 0.0, 0, 0
        for _ in range(int(self.rng.integers(1, 4))):
            self._spawn(float(self.rng.uniform(0.3, 0.9)) * self.length)

    def _spawn(self, pos: float | None = None) -> None:
        vid = f"av{self._next}"
        self._next += 1
        self._pos[vid] = self.length if pos is None else pos
        self._v[vid] = float(self.rng.uniform(0.0, 0.5 * self.target))

    @property
    def av_ids(self) -> list[str]:
        return sorted(self._pos, key=lambda i: self._pos[i])

    def observations(self) -> dict[str, ToyObservation]:
        ids = self.av_ids
        out = {}
        for k, i in enumerate(ids):
            v = self._v[i]
            if k > 0:
                lead = ids[k - 1]
                lv, lg = self._v[lead], self._pos[i] - self._pos[lead]
            else:
                lv, lg = 30.0, self.length
            if k + 1 < len(ids):
                fol = ids[k + 1]
                fv, fg = self._v[fol], self._pos[fol] - self._pos[i]
            else:
                fv, fg = 0.0, self.length
            f = np.array([v / 30, (lv - v) / 30, lg / self.length, (v - fv) / 30, fg / self.length], np.float32)
            out[i] = ToyObservation(i, f, float(self._pos[i]), v)
        return out

    def global_state(self):
        """The road as a centralised critic sees it (merge_scenario.global_state): every vehicle,
        each an AV on the main road; nothing waits to enter."""
        from merge_scenario.global_state import LANE_CLASSES, encode

        ids = self.av_ids
        return encode([self._pos[i] for i in ids], [LANE_CLASSES.index("main")] * len(ids),
                      [self._v[i] for i in ids], [True] * len(ids), [], self.length)

    def step(self, actions: dict[str, float]) -> ToyStep:
        lo, hi = ACCEL_BOUNDS
        for i in list(self._pos):
            a = float(np.clip(actions.get(i, 0.0), lo, hi))
            self._v[i] = max(self._v[i] + a, 0.0)
            self._pos[i] -= self._v[i]
        speeds = np.array(list(self._v.values()))
        reward = float(np.mean(np.maximum(1 - np.abs(speeds - self.target) / self.target, 0))) if len(speeds) else 0.0
        self._speed_sum += float(speeds.sum())
        self._veh_steps += len(speeds)
        self._max_avs = max(self._max_avs, len(speeds))
        for i in [i for i, p in self._pos.items() if p <= 0]:
            del self._pos[i], self._v[i]
            self._arrivals += 1
        if len(self._pos) < self.max_avs and self.rng.random() < self.spawn_prob:
            self._spawn()
        self._t += 1
        self._return += reward
        return ToyStep(reward, False, self._t >= self.horizon)

    def metrics(self):
        return ToyMetrics(self._seed, self._t, self._speed_sum / max(self._veh_steps, 1),
                          self._arrivals / max(self._t, 1) * 3600, self._return, 0, self._max_avs)

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class ToyMetrics:
    seed: int
    steps: int
    mean_speed: float
    outflow_veh_per_hour: float
    episode_return: float
    collisions: int
    max_avs: int

    def to_dict(self) -> dict:
        # Nothing waits to enter the toy road: the demand-counting metrics equal the plain ones.
        return {"scenario": "toy", "seed": self.seed, "steps": self.steps, "mean_speed": self.mean_speed,
                "system_mean_speed": self.mean_speed, "insertion_backlog": 0, "mean_waiting": 0.0,
                "mean_delay_s": 0.0, "total_time_spent_veh_h": 0.0,
                "outflow_veh_per_hour": self.outflow_veh_per_hour, "return": self.episode_return,
                "collisions": self.collisions, "max_avs": self.max_avs, "terminated": False, "truncated": True}
