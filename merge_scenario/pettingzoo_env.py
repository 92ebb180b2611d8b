"""A PettingZoo ParallelEnv over MergeSimulation: one agent per AV on the road.

Agents come and go every step, and PettingZoo's dynamic-agent conventions decide how:

* ``possible_agents`` lists every AV id the AV flow can create within the horizon
  ("rl_highway.0" ... ), fixed at construction. Many never enter when the insertion backlog
  is long, which PettingZoo's api test reports as a warning, not an error.
* An AV that enters during a step appears in ``env.agents`` and in that step's returned dicts
  (its first observation, the step's reward, terminated/truncated False, infos).
* An AV that leaves the network during a step is returned once more with ``terminated=True``,
  its reward for the step, ``infos[id]["left_network"] = True`` and, as its observation, the
  last one it had on the road (there is no observation of a vehicle that has gone; a made-up
  one would be Flow's -1001 leak in another form). It is then removed from ``env.agents``.
* A collision ends the episode: every agent ``terminated=True``. The horizon: every agent
  ``truncated=True``. Then ``env.agents`` is empty.
* PettingZoo ends an episode when ``env.agents`` is empty, but the road can be empty of AVs
  for a while (at the start, and between AVs in merge0). So ``reset`` and ``step`` drive the
  simulation with SUMO's IDM through stretches with no AV on the road, until an AV is present
  or the episode is over; ``infos[id]["skipped_steps"]`` counts them and their rewards go to
  no agent (the simulation's own metrics still count every step).

Every agent present receives the step's shared reward (docs/scenario.md), new arrivals included.
Spaces: observation Box(-inf, inf, (5,), float32) in FEATURE_NAMES order; action Box(-1.5, 1.5,
(1,), float32), an acceleration in m/s^2 (a plain float is accepted too).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .config import ACCEL_BOUNDS, ScenarioConfig, ScenarioError, get_scenario
from .network import AV_FLOW_ID, FLOW_BEGIN
from .observation import NUM_FEATURES, AVObservation
from .simulation import MergeSimulation

try:
    from gymnasium import spaces
    from pettingzoo import ParallelEnv
except ImportError as e:  # pragma: no cover - both are pinned in requirements.txt
    raise ImportError("the PettingZoo wrapper needs pettingzoo and gymnasium") from e


def possible_av_ids(cfg: ScenarioConfig) -> list[str]:
    """Ids SUMO gives the AV flow's vehicles up to the end of the episode (with sampled inflows or
    AV share: of the episode with the most AVs any draw can give)."""
    if cfg.extremes("inflow_process") != ("periodic",):
        raise ScenarioError("inflow_process", "the PettingZoo environment names its possible agents in advance, "
                                              f"which needs periodic inflows, got {cfg.inflow_process!r}")
    av_inflow = max(h * a for h in cfg.extremes("highway_inflow") for a in cfg.extremes("av_share"))
    if av_inflow <= 0:
        return []
    period = 3600.0 / av_inflow
    count = int(math.floor((cfg.episode_seconds - FLOW_BEGIN) / period)) + 1
    return [f"{AV_FLOW_ID}.{k}" for k in range(max(count, 0))]


class MergeParallelEnv(ParallelEnv):
    metadata = {"name": "avfleet_merge_v0", "render_modes": [], "is_parallelizable": False}

    def __init__(self, scenario: str | ScenarioConfig = "merge0", render_mode: str | None = None,
                 **overrides: Any):
        if render_mode is not None:
            raise ValueError("rendering is not supported; use sumo_output and `avfleet plot timespace`")
        self.render_mode = None
        self.cfg = get_scenario(scenario, **overrides)
        self.sim = MergeSimulation(self.cfg)
        self.possible_agents = possible_av_ids(self.cfg)
        self.agents: list[str] = []
        self._next_seed = self.cfg.seed
        self._last_obs: dict[str, np.ndarray] = {}
        self._obs_space = spaces.Box(-np.inf, np.inf, shape=(NUM_FEATURES,), dtype=np.float32)
        self._act_space = spaces.Box(ACCEL_BOUNDS[0], ACCEL_BOUNDS[1], shape=(1,), dtype=np.float32)

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_space

    # ------------------------------------------------------------------

    def _skip_empty(self) -> int:
        """IDM steps while no AV is on the road and the episode goes on."""
        skipped = 0
        while not self.sim.done and not self.sim.av_ids:
            self.sim.step()
            skipped += 1
        return skipped

    def _info(self, obs: AVObservation, skipped: int) -> dict:
        return {"position": obs.position, "speed": obs.speed, "edge": obs.edge, "lane": obs.lane,
                "step": self.sim.step_index, "time": self.sim.time, "skipped_steps": skipped,
                "left_network": False}

    def reset(self, seed: int | None = None,
              options: dict | None = None) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        if seed is not None:
            self._next_seed = int(seed)
        self.sim.reset(self._next_seed)
        self._next_seed += 1
        skipped = self._skip_empty()
        obs = self.sim.observations()
        self.agents = list(obs)
        self._last_obs = {vid: o.features for vid, o in obs.items()}
        infos = {vid: self._info(o, skipped) for vid, o in obs.items()}
        return dict(self._last_obs), infos

    def step(self, actions: dict[str, Any]) -> tuple[dict[str, np.ndarray], dict[str, float], dict[str, bool],
                                                     dict[str, bool], dict[str, dict[str, Any]]]:
        if not self.agents:
            raise RuntimeError("the episode is over; call reset()")
        accel = {}
        for vid, a in actions.items():
            if vid in self._last_obs:
                accel[vid] = float(np.asarray(a, dtype=np.float64).reshape(-1)[0])
        res = self.sim.step(accel)
        skipped = 0
        if not res.done and not self.sim.av_ids:
            # Every AV left: continue with IDM until one enters (or the episode ends).
            skipped = self._skip_empty()
        obs = self.sim.observations()
        prev = self.agents
        returned: list[str] = list(prev) + [vid for vid in obs if vid not in self._last_obs]
        observations, rewards, terminated, truncated, infos = {}, {}, {}, {}, {}
        over = self.sim.done
        for vid in returned:
            if vid in obs:
                observations[vid] = obs[vid].features
                infos[vid] = self._info(obs[vid], skipped)
                terminated[vid] = res.terminated
            else:  # left the network this step: last observation it had on the road
                observations[vid] = self._last_obs[vid]
                infos[vid] = {"left_network": True, "step": res.step_index, "time": res.time,
                              "skipped_steps": skipped}
                terminated[vid] = True
            truncated[vid] = over and not terminated[vid]
            rewards[vid] = res.reward
        self.agents = [] if over else [vid for vid in returned if vid in obs]
        self._last_obs = {vid: obs[vid].features for vid in self.agents}
        return observations, rewards, terminated, truncated, infos

    def render(self) -> None:
        return None

    def close(self) -> None:
        self.sim.close()

    def state(self) -> np.ndarray:
        """All AV features stacked closest-to-exit first, shape (N, 5) (N varies)."""
        return self.sim.features()
