"""The decentralised fleet, in one process: what `avfleet run` does over ROS, without ROS.

Per control step, exactly as the bridge and the controller nodes do it: the slot pool binds new
AVs; every bound AV's ``VehicleController`` hears the other bound AVs through its receiver-side
communication model and computes its own action; AVs without a slot (or without an action) are
driven by SUMO's IDM. A policy that hears the roadside unit also attends to the ramp vehicles of the
step's view. With loss 0 and the lockstep bridge, a fleet run reproduces this episode bit for bit;
here it costs no messages, so loss sweeps run fast.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from fleet_control.comms import CommConfig, LinkStats
from fleet_control.controller import Heard, VehicleController
from fleet_control.roadside_view import hears_roadside, trained_range
from fleet_control.slots import SlotPool
from merge_scenario.roadside import RoadsideUnit, ramp_features

if TYPE_CHECKING:
    from fleet_policy.policy import Policy
    from merge_scenario.simulation import MergeSimulation


def run_episode(sim: MergeSimulation, policy: Policy, *, pool: int, comm: CommConfig, seed: int, episode: int = 0,
                on_step: Callable[[int], None] | None = None, roadside_range: float | None = None) -> dict:
    """Run one episode; returns the scenario's metrics plus the fleet's command counters.
    A policy that hears the roadside unit reads each step's view of a unit at the merges of range
    ``roadside_range`` (default: the one it trained with); every controller has it (the ROS fleet's
    controllers use a view only of their own step: ``SlotController``)."""
    sim.reset(seed)
    unit = None
    if hears_roadside(policy):
        unit = RoadsideUnit(sim.net, roadside_range or trained_range(policy))
    slots = SlotPool(pool)
    controllers: dict[int, VehicleController] = {}
    applied = 0
    links = LinkStats()
    done = False
    while not done:
        step = sim.step_index
        slots.update(list(sim.av_ids))
        obs = sim.observations()
        heard = {vid: Heard(vid, np.asarray(obs[vid].features, np.float32), float(obs[vid].position))
                 for vid in slots.bound.values()}
        actions = {}
        ramp = None if unit is None else ramp_features(unit.rows(sim))
        for slot, vid in slots.bound.items():
            ctrl = controllers.get(slot)
            if ctrl is None or ctrl.vehicle_id != vid:
                if ctrl is not None:
                    links.add(ctrl.receiver.totals())
                ctrl = controllers[slot] = VehicleController(policy, comm, vid, episode)
            decision = ctrl.decide(step, heard[vid], heard.values(), ramp)
            if decision.accel is not None:
                actions[vid] = decision.accel
        applied += len(actions)
        done = sim.step(actions).done
        if on_step:
            on_step(step)
    for ctrl in controllers.values():
        links.add(ctrl.receiver.totals())
    return {"episode": episode, "seed": seed, **sim.metrics().to_dict(),
            "commands_applied": applied, "avs_uncontrolled": len(slots.ever_unbound),
            "delivered_ratio": links.ratio}
