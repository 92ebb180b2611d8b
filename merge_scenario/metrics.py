"""Per-episode metrics, accumulated step by step inside MergeSimulation.

Demand exceeds the merge's capacity, so a queue of vehicles waiting to enter builds up at the
entrances. A metric taken over the vehicles *in* the network alone rewards holding that queue
back (AVs crawling near the entrance keep SUMO from inserting the next vehicles), so the metrics
that count the whole demand stand beside it. With N_k the vehicles in the network and W_k the
vehicles waiting to enter at the end of control step k (K steps of dt seconds), v_ik the speeds:

    mean_speed             = sum_k sum_i v_ik / sum_k N_k          (Flow's metric: in the network only)
    system_mean_speed      = sum_k sum_i v_ik / sum_k (N_k + W_k)  (a waiting vehicle counts at 0 m/s)
    mean_waiting           = sum_k W_k / K;  insertion_backlog = W_K
    total_time_spent_veh_h = sum_k (N_k + W_k) * dt / 3600
    vehicles_scheduled     = departures + insertion_backlog        (the demand of the episode)
    mean_delay_s           = sum over scheduled vehicles of (timeLoss + departDelay) / vehicles_scheduled
    outflow_veh_per_hour   = arrivals / (K * dt) * 3600

``mean_speed`` is what SUMO's summary output gives when its ``meanSpeed`` rows at the same times
are weighted by ``running``; ``system_mean_speed`` weights them by ``running + waiting``; the
delay is SUMO's own tripinfo ``timeLoss + departDelay`` (unfinished and undeparted trips
included). tests/test_scenario_outputs.py checks each against SUMO's files.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields


@dataclass(frozen=True)
class EpisodeMetrics:
    scenario: str
    seed: int
    steps: int                    # control steps taken
    sim_time: float               # simulated seconds
    mean_speed: float             # m/s, vehicles in the network, all control steps
    system_mean_speed: float      # m/s, vehicles in the network or waiting to enter (at 0 m/s)
    outflow_veh_per_hour: float   # arrivals / sim_time * 3600
    vehicles_scheduled: int       # demand: vehicles inserted plus vehicles still waiting to enter
    departures: int               # vehicles inserted (initial vehicles included)
    mean_waiting: float           # vehicles waiting to enter, mean over control steps
    insertion_backlog: int        # vehicles waiting to enter at the episode end
    total_time_spent_veh_h: float  # vehicle-hours in the network or waiting to enter
    mean_delay_s: float           # per scheduled vehicle: SUMO's timeLoss + departDelay
    episode_return: float         # sum of step rewards ("return" in to_dict)
    collisions: int               # collision events (the first one ends the episode)
    max_avs: int                  # AVs present, max over control steps
    mean_avs: float               # AVs present, mean over control steps
    max_controlled: int           # AVs that received an action, max over control steps
    mean_controlled: float
    idm_av_steps: int             # (AV, step) pairs with no action: driven by SUMO's IDM
    arrivals: int                 # vehicles that left the network
    av_departures: int            # AVs inserted
    max_vehicles: int
    mean_vehicles: float
    terminated: bool              # ended by a collision
    truncated: bool               # ended by the horizon
    # The values of the scenario's sampled fields drawn for this episode (config.SAMPLED_FIELDS);
    # None where the scenario samples nothing, and then absent from to_dict().
    scenario_draw: dict | None = field(default=None, hash=False)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["return"] = d.pop("episode_return")
        if d["scenario_draw"] is None:
            del d["scenario_draw"]  # the results of fixed traffic keep the keys they always had
        return d


# The keys of EpisodeMetrics.to_dict() that every episode has: what two runs of one episode must
# agree on (the drawn traffic, ``scenario_draw``, is a function of the seed and the config).
METRIC_KEYS = tuple("return" if f.name == "episode_return" else f.name for f in fields(EpisodeMetrics)
                    if f.name != "scenario_draw")


class MetricsAccumulator:
    """Running sums; cheap enough to update on every control step."""

    __slots__ = ("speed_sum", "vehicle_steps", "waiting_steps", "waiting", "steps", "episode_return",
                 "collisions", "max_avs", "av_steps", "max_controlled", "controlled_steps",
                 "idm_av_steps", "arrivals", "departures", "av_departures", "max_vehicles")

    def __init__(self) -> None:
        self.speed_sum = 0.0
        self.vehicle_steps = 0
        self.waiting_steps = 0
        self.waiting = 0  # at the end of the last step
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

    def record_step(self, speed_sum: float, num_vehicles: int, waiting: int, num_avs: int,
                    controlled: int, idm_avs: int, reward: float) -> None:
        self.steps += 1
        self.speed_sum += speed_sum
        self.vehicle_steps += num_vehicles
        if num_vehicles > self.max_vehicles:
            self.max_vehicles = num_vehicles
        self.waiting_steps += waiting
        self.waiting = waiting
        self.av_steps += num_avs
        if num_avs > self.max_avs:
            self.max_avs = num_avs
        self.controlled_steps += controlled
        if controlled > self.max_controlled:
            self.max_controlled = controlled
        self.idm_av_steps += idm_avs
        self.episode_return += reward

    def finish(self, scenario: str, seed: int, control_dt: float, total_delay_s: float,
               terminated: bool, truncated: bool, scenario_draw: dict | None = None) -> EpisodeMetrics:
        """``total_delay_s``: SUMO's timeLoss + departDelay summed over every scheduled vehicle;
        ``scenario_draw``: the episode's drawn scenario fields, if any."""
        steps = max(self.steps, 1)
        sim_time = self.steps * control_dt
        system_steps = self.vehicle_steps + self.waiting_steps
        scheduled = self.departures + self.waiting
        return EpisodeMetrics(
            scenario=scenario, seed=seed, steps=self.steps, sim_time=sim_time,
            mean_speed=self.speed_sum / self.vehicle_steps if self.vehicle_steps else 0.0,
            system_mean_speed=self.speed_sum / system_steps if system_steps else 0.0,
            outflow_veh_per_hour=self.arrivals / sim_time * 3600.0 if sim_time > 0 else 0.0,
            vehicles_scheduled=scheduled, departures=self.departures,
            mean_waiting=self.waiting_steps / steps, insertion_backlog=self.waiting,
            total_time_spent_veh_h=system_steps * control_dt / 3600.0,
            mean_delay_s=total_delay_s / scheduled if scheduled else 0.0,
            episode_return=self.episode_return, collisions=self.collisions,
            max_avs=self.max_avs, mean_avs=self.av_steps / steps,
            max_controlled=self.max_controlled, mean_controlled=self.controlled_steps / steps,
            idm_av_steps=self.idm_av_steps, arrivals=self.arrivals,
            av_departures=self.av_departures, max_vehicles=self.max_vehicles,
            mean_vehicles=self.vehicle_steps / steps, terminated=terminated, truncated=truncated,
            scenario_draw=dict(scenario_draw) if scenario_draw is not None else None,
        )
