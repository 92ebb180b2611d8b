"""The size bounds (``fleet_contract.bounds``) of a scenario's fleet: what its bridge can send."""

from __future__ import annotations

from typing import Any

from fleet_contract.bounds import Bounds
from merge_scenario import FEATURE_NAMES, ScenarioConfig
from merge_scenario.config import MAX_RAMPS, VEHICLE_LENGTH


def scenario_bounds(cfg: Any, pool: int) -> Bounds:
    """Bounds of a run of scenario ``cfg``: its one-lane network holds at most one vehicle per
    vehicle length of road, plus a few on each junction's internal lanes."""
    vehicles = int(cfg.total_edge_length // VEHICLE_LENGTH) + 4 * (cfg.ramps + 1)
    return Bounds(features=len(FEATURE_NAMES), pool=pool, vehicles=vehicles)


def largest_bounds(pool: int) -> Bounds:
    """Bounds that hold for every scenario: its largest network (every on-ramp it may have)."""
    return scenario_bounds(ScenarioConfig(ramps=MAX_RAMPS), pool)
