"""Which simulation a trainer or evaluator runs: a picklable description, built inside each worker.

``EnvSpec("merge0")`` is the SUMO merge scenario from ``merge_scenario`` (one libsumo
simulation per process, so it is only ever built inside a rollout worker or the evaluator);
``EnvSpec("toy")`` is ``training.toy.ToyRoad``, a pure-numpy stand-in with the same interface
used by the fast learning tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

TOY = "toy"


@dataclass(frozen=True)
class EnvSpec:
    scenario: str
    overrides: dict[str, Any] = field(default_factory=dict)

    @property
    def is_toy(self) -> bool:
        return self.scenario == TOY

    def config(self):
        """The scenario's validated config (None for the toy)."""
        if self.is_toy:
            return None
        from merge_scenario import get_scenario

        return get_scenario(self.scenario, **self.overrides)

    def make(self, sumo_output=None):
        """The environment; ``sumo_output``: a folder for SUMO's outputs of every episode."""
        if self.is_toy:
            from .toy import ToyRoad

            if sumo_output is not None:
                raise ValueError("the toy road writes no SUMO output")
            return ToyRoad(**self.overrides)
        from merge_scenario import MergeSimulation

        return MergeSimulation(self.config(), sumo_output=sumo_output)

    def feature_names(self) -> tuple[str, ...]:
        if self.is_toy:
            from .toy import FEATURE_NAMES
        else:
            from merge_scenario import FEATURE_NAMES
        return tuple(FEATURE_NAMES)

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
        return int(self.config().num_rl)

    def horizon(self) -> int:
        if self.is_toy:
            from .toy import ToyRoad

            return ToyRoad(**self.overrides).horizon
        return int(self.config().horizon)

    def describe(self) -> dict[str, Any]:
        if self.is_toy:
            return {"name": TOY, **self.overrides}
        return self.config().to_dict()
