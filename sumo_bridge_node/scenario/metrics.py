"""Per-episode metrics, accumulated step by step inside MergeSimulation.

``mean_speed`` is over all vehicles and all control steps, weighted by vehicle: the sum of every
vehicle's speed at the end of every control step divided by the number of (vehicle, step) pairs.
That is what SUMO's own summary output gives when its ``meanSpeed`` rows at the same times are
weighted by ``running`` (tests/test_scenario_outputs.py checks the two agree). ``outflow`` counts
vehicles leaving the end of ``center`` over the simulated time of the episode.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class EpisodeMetrics:
    scenario: str
    seed: int
    steps: int                    # control steps taken
    sim_time: float               # simulated seconds
    mean_speed: float             # m/s, all vehicles, all control steps
    outflow_veh_per_hour: float   # arrivals / sim_time * 3600
    episode_return: float         # sum of step rewards ("return" in to_dict)
    collisions: int               # collision events (the first one ends the episode)
    max_avs: int                  # AVs present, max over control steps
    mean_avs: float               # AVs present, mean over control steps
    max_controlled: int           # AVs that received an action, max over control steps
    mean_controlled: float
    idm_av_steps: int             # (AV, step) pairs with no action: driven by SUMO's IDM
    arrivals: int                 # vehicles that left the network
    departures: int               # vehicles inserted (initial vehicles included)
    av_departures: int            # AVs inserted
    insertion_backlog: int        # vehicles due to enter but still waiting at the episode end
    max_vehicles: int
    mean_vehicles: float
    terminated: bool              # ended by a collision
    truncated: bool               # ended by the horizon

    def to_dict(self) -> dict:
        d = asdict(self)
        d["return"] = d.pop("episode_return")
        return d


class MetricsAccumulator:
    """Running sums; cheap enough to update on every control step."""

    __slots__ = ("speed_sum", "vehicle_steps", "steps", "episode_return", "collisions", "max_avs",
                 "av_steps", "max_controlled", "controlled_steps", "idm_av_steps", "arrivals",
                 "departures", "av_departures", "max_vehicles")

    def __init__(self) -> None:
        self.speed_sum = 0.0
        self.vehicle_steps = 0
        self.steps = 0
        self.episode_return = 0.0
        self.collisions = 0
        self.max_avs = 0
        self.av_steps = 0
        self.max_controlled = 0
        self.controlled_steps = 0
        self.idm_av_steps = 0
        self.arrivals = 0
        self.departures = 0
        self.av_departures = 0
        self.max_vehicles = 0

    def record_step(self, speed_sum: float, num_vehicles: int, num_avs: int, controlled: int,
                    idm_avs: int, reward: float) -> None:
        self.steps += 1
        self.speed_sum += speed_sum
        self.vehicle_steps += num_vehicles
        if num_vehicles > self.max_vehicles:
            self.max_vehicles = num_vehicles
        self.av_steps += num_avs
        if num_avs > self.max_avs:
            self.max_avs = num_avs
        self.controlled_steps += controlled
        if controlled > self.max_controlled:
            self.max_controlled = controlled
        self.idm_av_steps += idm_avs
        self.episode_return += reward

    def finish(self, scenario: str, seed: int, sim_time: float, backlog: int, terminated: bool,
               truncated: bool) -> EpisodeMetrics:
        steps = max(self.steps, 1)
        return EpisodeMetrics(
            scenario=scenario, seed=seed, steps=self.steps, sim_time=sim_time,
            mean_speed=self.speed_sum / self.vehicle_steps if self.vehicle_steps else 0.0,
            outflow_veh_per_hour=self.arrivals / sim_time * 3600.0 if sim_time > 0 else 0.0,
            episode_return=self.episode_return, collisions=self.collisions,
            max_avs=self.max_avs, mean_avs=self.av_steps / steps,
            max_controlled=self.max_controlled, mean_controlled=self.controlled_steps / steps,
            idm_av_steps=self.idm_av_steps, arrivals=self.arrivals, departures=self.departures,
            av_departures=self.av_departures, insertion_backlog=backlog,
            max_vehicles=self.max_vehicles, mean_vehicles=self.vehicle_steps / steps,
            terminated=terminated, truncated=truncated,
        )
