"""Which simulation a trainer or evaluator runs: a picklable description, built inside each worker.

``EnvSpec("merge0")`` is the SUMO merge scenario from ``merge_scenario`` (one libsumo
simulation per process, so it is only ever built inside a rollout worker or the evaluator);
``EnvSpec("toy")`` is ``training.toy.ToyRoad``, a pure-numpy stand-in with the same interface
used by the fast learning tests. ``EnvSpec("merge0+merge1+merge2")`` trains across contexts: each
episode runs one of the named scenarios, chosen by its traffic seed (``ScenarioMix``), so which
context an episode gets depends on neither the worker count nor which worker ran it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

TOY = "toy"
MIX = "+"  # joins the scenarios of a cross-context training: "merge0+merge1+merge2"


def context_index(seed: int, contexts: int) -> int:
    """Which of a mix's ``contexts`` scenarios the episode of traffic seed ``seed`` runs."""
    return int(seed) % contexts


@dataclass(frozen=True)
class EnvSpec:
    scenario: str
    overrides: dict[str, Any] = field(default_factory=dict)

    @property
    def is_toy(self) -> bool:
        return self.scenario == TOY

    @property
    def contexts(self) -> tuple[str, ...]:
        """The scenarios an episode may run: one, or those of a mix."""
        return tuple(self.scenario.split(MIX))

    def configs(self) -> list:
        """Every context's validated config, each with the same overrides (raises ScenarioError)."""
        from merge_scenario import ScenarioError, get_scenario

        if len(set(self.contexts)) != len(self.contexts) or TOY in self.contexts and len(self.contexts) > 1:
            raise ScenarioError("scenario", f"a mix names distinct SUMO scenarios, got {self.scenario!r}")
        return [get_scenario(name, **self.overrides) for name in self.contexts]

    def config(self):
        """The scenario's validated config (None for the toy; a mix's first context)."""
        if self.is_toy:
            return None
        return self.configs()[0]

    def make(self, sumo_output=None):
        """The environment; ``sumo_output``: a folder for SUMO's outputs of every episode."""
        if self.is_toy:
            from .toy import ToyRoad

            if sumo_output is not None:
                raise ValueError("the toy road writes no SUMO output")
            return ToyRoad(**self.overrides)
        from merge_scenario import MergeSimulation

        cfgs = self.configs()
        if len(cfgs) > 1:
            if sumo_output is not None:
                raise ValueError("a mix of scenarios writes no SUMO output: evaluate on one of them")
            return ScenarioMix(cfgs)
        return MergeSimulation(cfgs[0], sumo_output=sumo_output)

    def feature_names(self) -> tuple[str, ...]:
        if self.is_toy:
            from .toy import FEATURE_NAMES
        else:
            from merge_scenario import FEATURE_NAMES
        return tuple(FEATURE_NAMES)

    def feature_length(self) -> float:
        """L, the length the gap features are divided by (merge_scenario/observation.py), read from the
        network SUMO builds (cached; no simulation starts); a mix's contexts must share it."""
        if self.is_toy:
            from .toy import ToyRoad

            return float(ToyRoad(**self.overrides).length)
        from merge_scenario import network

        lengths = {network.network_info(str(network.scenario_files(c).net)).feature_length for c in self.configs()}
        if len(lengths) > 1:
            raise ValueError(f"the contexts of {self.scenario} divide their gaps by different network lengths "
                             f"({', '.join(f'{x:.2f} m' for x in sorted(lengths))})")
        return lengths.pop()

    def idm_base(self) -> dict[str, float]:
        """The 'idm' action mean's parameters (fleet_policy.idm_base): the scenario's vehicle type (the
        bounded IDM's defaults, fleet_control.classical), the features' scales and the action bounds."""
        from merge_scenario.config import IDM_ACCEL, IDM_DECEL, IDM_DELTA, IDM_TAU, MIN_GAP
        from merge_scenario.observation import SPEED_SCALE

        low, high = self.accel_bounds()
        return {"v0": SPEED_SCALE, "T": IDM_TAU, "s0": MIN_GAP, "a": IDM_ACCEL, "b": IDM_DECEL, "delta": IDM_DELTA,
                "speed_scale": SPEED_SCALE, "gap_scale": self.feature_length(), "low": low, "high": high}

    def accel_bounds(self) -> tuple[float, float]:
        if self.is_toy:
            from .toy import ACCEL_BOUNDS
        else:
            from merge_scenario import ACCEL_BOUNDS
        return tuple(float(x) for x in ACCEL_BOUNDS)  # type: ignore[return-value]

    def num_rl(self) -> int:
        if self.is_toy:
            from .toy import ToyRoad

            return ToyRoad(**self.overrides).num_rl
        return max(int(c.num_rl) for c in self.configs())

    def horizon(self) -> int:
        if self.is_toy:
            from .toy import ToyRoad

            return ToyRoad(**self.overrides).horizon
        return max(int(c.horizon) for c in self.configs())

    def describe(self) -> dict[str, Any]:
        if self.is_toy:
            return {"name": TOY, **self.overrides}
        cfgs = self.configs()
        if len(cfgs) > 1:
            return {"name": self.scenario, "contexts": [c.to_dict() for c in cfgs]}
        return cfgs[0].to_dict()


class ScenarioMix:
    """The environment of a cross-context training: each ``reset(seed)`` runs the scenario
    ``configs[seed % len(configs)]``. libsumo holds one simulation per process, so the mix keeps one
    MergeSimulation open and replaces it when an episode's context differs from the last one's."""

    def __init__(self, configs):
        self.configs = list(configs)
        self.sim = None

    def reset(self, seed: int) -> None:
        from merge_scenario import MergeSimulation

        cfg = self.configs[context_index(seed, len(self.configs))]
        if self.sim is None or self.sim.cfg is not cfg:
            self.close()
            self.sim = MergeSimulation(cfg)
        self.sim.reset(seed)

    def observations(self):
        return self.sim.observations()

    @property
    def net(self):
        """The episode's road (merge_scenario.network.NetworkInfo), which a roadside unit is built on."""
        return self.sim.net

    def lane_vehicles(self, lanes):
        return self.sim.lane_vehicles(lanes)

    def global_state(self):
        return self.sim.global_state()

    def step(self, actions):
        return self.sim.step(actions)

    def metrics(self):
        return self.sim.metrics()

    def close(self) -> None:
        if self.sim is not None:
            self.sim.close()
            self.sim = None
