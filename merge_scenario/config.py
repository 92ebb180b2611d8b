"""Scenario parameters: Flow's merge0/merge1/merge2 as data, the dense presets, validated variants.

A ``ScenarioConfig`` is a frozen dataclass so that it can be hashed (it keys the file cache),
shipped to rollout subprocesses and written to JSON without surprises. Every field is checked in
``__post_init__``; a bad value raises ``ScenarioError`` naming the field, so a typo in a sweep
fails at construction, not 700 steps into an episode.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

from . import sampling
from .reward import REWARDS, SERVED_REWARDS

INFLOW_PROCESSES = ("periodic", "poisson")
# The fields that may hold a distribution spec instead of a value ("uniform:0.1:0.4",
# "choice:periodic|poisson"), drawn per episode from its traffic seed (sampling.py;
# docs/scenario.md, "Random traffic").
SAMPLED_FIELDS = ("highway_inflow", "av_share", "ramp_inflow", "inflow_process")
# Ramp metering at every on-ramp (merge_scenario/metering.py): "off", Flow's benchmark, or "alinea".
RAMP_METERING = ("off", "alinea")
# A ramp meter's green, one vehicle per green (s): the highest rate it can meter is 3600/green veh/h,
# and at that rate the light stays green.
METER_GREEN_S = 2.0

# Most on-ramps of a highway: 20 merges are about 12 km of road.
MAX_RAMPS = 20
# The longest episode, in control steps: 133x Flow's 750, about 28 h of traffic at the 1 s control
# step. Longer is a typo (an extra zero: hours of wall time, a growing per-step log), not a study.
HORIZON_MAX = 100_000

# Acceleration bounds of an AV action (m/s^2), Flow's max_accel = max_decel = 1.5.
ACCEL_BOUNDS = (-1.5, 1.5)

# Vehicle geometry shared by humans and AVs (docs/scenario.md). Kept as module constants, not fields:
# the observation normalisation and the hand-checked tests depend on them.
VEHICLE_LENGTH = 5.0
MIN_GAP = 2.5

# The one driver model of humans and AVs: SUMO's IDM with these parameters (network.vtypes_xml; the
# exponent is SUMO's default, which the file leaves unset); every maxSpeed is 30 m/s (observation.SPEED_SCALE).
IDM_ACCEL = 2.6  # m/s^2
IDM_DECEL = 4.5  # m/s^2
IDM_TAU = 1.0    # s, the desired time headway
IDM_DELTA = 4.0


class ScenarioError(ValueError):
    """An invalid scenario parameter. ``field`` names the offending field."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f"{field_name}: {message}")
        self.field = field_name


def _number(name: str, value: Any, *, integer: bool = False) -> float:
    # bool is an int subclass; True as a horizon is always a mistake.
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        kind = "an integer" if integer else "a number"
        raise ScenarioError(name, f"must be {kind}, got {value!r}")
    if integer and not (isinstance(value, int) or float(value).is_integer()):
        raise ScenarioError(name, f"must be an integer, got {value!r}")
    if not math.isfinite(value):
        raise ScenarioError(name, f"must be finite, got {value!r}")
    return value


@dataclass(frozen=True)
class ScenarioConfig:
    """Everything that defines one merge scenario. Defaults are Flow's merge0."""

    name: str = "merge0"

    # --- traffic (veh/h) ---
    highway_inflow: float = 2000.0   # humans + AVs entering at the start of inflow_highway
    av_share: float = 0.1            # fraction of highway_inflow that is AVs
    ramp_inflow: float = 100.0       # humans entering at the start of inflow_merge
    num_rl: int = 5                  # AVs the padded MLP baseline controls (Flow's NUM_RL)
    initial_vehicles: int = 5        # humans at speed 0 spread evenly over the network at t=0
    depart_speed_highway: float = 10.0
    depart_speed_ramp: float = 7.5
    # How each inflow inserts its vehicles: "periodic", Flow's (SUMO's vehsPerHour: one vehicle
    # every 3600/rate s, the same pattern on every seed), or "poisson" (exponential gaps at the
    # same mean rate, drawn from the episode's seed).
    inflow_process: str = "periodic"
    # Ramp metering by ALINEA (docs/networks.md, "Ramp metering"): every alinea_period_s the rate
    # r = r_prev + alinea_gain * (alinea_setpoint - o), o the occupancy (%) of an induction loop
    # downstream of the merge, clipped to [alinea_min_rate, alinea_max_rate] veh/h; a light at
    # the ramp's entrance node gives one vehicle per green every 3600/r s.
    ramp_metering: str = "off"
    alinea_setpoint: float = 11.0     # o*, percent occupancy (tuned: avfleet tune-alinea)
    alinea_gain: float = 140.0        # K_R, veh/h per percent (tuned)
    alinea_period_s: float = 30.0
    alinea_min_rate: float = 180.0    # veh/h
    alinea_max_rate: float = 3600.0 / METER_GREEN_S  # veh/h: the light stays green

    # --- network (m, m/s) ---
    pre_merge_length: float = 500.0   # edge `left`
    post_merge_length: float = 100.0  # edge `center`
    merge_length: float = 100.0       # edge `bottom`
    inflow_edge_length: float = 100.0  # edges `inflow_highway` and `inflow_merge`
    speed_limit: float = 30.0
    # On-ramps along the highway, each a copy of Flow's merge (docs/networks.md, "Highways with
    # several merges"); 1 is Flow's network.
    ramps: int = 1

    # --- time ---
    horizon: int = 750        # control steps per episode
    sim_step: float = 0.5     # SUMO step length (s)
    sims_per_step: int = 2    # SUMO steps per control step

    # --- control / reward ---
    speed_mode: int = 9       # applied to every vehicle at departure (docs/scenario.md)
    target_velocity: float = 20.0  # the reward's desired speed (m/s)
    # The step reward (scenario.reward, merge_scenario/reward.py): "flow", the benchmark's and the
    # paper's, counts the vehicles in the network; "demand" counts the vehicles waiting to enter
    # too; "time-spent" and "distance" count the vehicles served, against the episode's demand.
    reward: str = "flow"

    seed: int = 0

    def __post_init__(self) -> None:
        specs = self._specs()
        if specs:
            self._check_draws(specs)
            return
        if not isinstance(self.name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", self.name):
            raise ScenarioError("name", f"must be 1-64 letters, digits, '_', '.', '-', got {self.name!r}")
        if self.reward not in REWARDS:
            raise ScenarioError("reward", f"must be one of {', '.join(REWARDS)}, got {self.reward!r}")
        if self.inflow_process not in INFLOW_PROCESSES:
            raise ScenarioError("inflow_process", f"must be one of {', '.join(INFLOW_PROCESSES)}, "
                                                  f"got {self.inflow_process!r}")
        if self.ramp_metering not in RAMP_METERING:
            raise ScenarioError("ramp_metering", f"must be one of {', '.join(RAMP_METERING)}, "
                                                 f"got {self.ramp_metering!r}")
        for f in fields(self):
            if f.name in ("name", "reward", "inflow_process", "ramp_metering"):
                continue
            value = getattr(self, f.name)
            integer = f.type in ("int", int)
            _number(f.name, value, integer=integer)
            if integer and not isinstance(value, int):
                object.__setattr__(self, f.name, int(value))  # 5.0 -> 5, so hashes agree
            elif not integer and isinstance(value, int):
                object.__setattr__(self, f.name, float(value))

        def need(name: str, ok: bool, what: str) -> None:
            if not ok:
                raise ScenarioError(name, f"{what}, got {getattr(self, name)!r}")

        need("highway_inflow", 0 <= self.highway_inflow <= 10000, "must be in [0, 10000] veh/h")
        need("av_share", 0 <= self.av_share <= 1, "must be in [0, 1]")
        need("ramp_inflow", 0 <= self.ramp_inflow <= 10000, "must be in [0, 10000] veh/h")
        need("num_rl", 0 <= self.num_rl <= 1000, "must be in [0, 1000]")
        # The junction at `center` has radius 10 m; shorter approach edges make netconvert
        # produce degenerate geometry.
        for name in ("pre_merge_length", "post_merge_length", "merge_length", "inflow_edge_length"):
            need(name, 20 <= getattr(self, name) <= 100000, "must be in [20, 100000] m")
        need("speed_limit", 1 <= self.speed_limit <= 100, "must be in [1, 100] m/s")
        need("ramps", 1 <= self.ramps <= MAX_RAMPS, f"must be in [1, {MAX_RAMPS}]")
        need("depart_speed_highway", 0 <= self.depart_speed_highway <= self.speed_limit,
             "must be in [0, speed_limit]")
        need("depart_speed_ramp", 0 <= self.depart_speed_ramp <= self.speed_limit,
             "must be in [0, speed_limit]")
        need("horizon", 1 <= self.horizon <= HORIZON_MAX, f"must be in [1, {HORIZON_MAX}] control steps")
        need("sim_step", 0.01 <= self.sim_step <= 10, "must be in [0.01, 10] s")
        # SUMO rounds times to milliseconds; a step that is not a whole number of ms drifts.
        need("sim_step", abs(self.sim_step * 1000 - round(self.sim_step * 1000)) < 1e-6,
             "must be a whole number of milliseconds")
        need("sims_per_step", 1 <= self.sims_per_step <= 1000, "must be in [1, 1000]")
        need("speed_mode", 0 <= self.speed_mode <= 127, "must be a SUMO speed-mode bitset in [0, 127]")
        need("target_velocity", 0 < self.target_velocity <= 100, "must be in (0, 100] m/s")
        need("seed", 0 <= self.seed <= 2**31 - 1, "must be in [0, 2^31 - 1]")
        need("reward", self.reward not in SERVED_REWARDS or self.highway_inflow + self.ramp_inflow > 0,
             "needs a demand to measure against (highway_inflow + ramp_inflow > 0)")
        self._check_alinea(need)
        # Initial vehicles are spread over the network; more than fit bumper to bumper is an error.
        capacity = int(self.total_edge_length // (VEHICLE_LENGTH + MIN_GAP))
        need("initial_vehicles", 0 <= self.initial_vehicles <= capacity,
             f"must be in [0, {capacity}] (vehicles that fit on the network)")

    def _check_alinea(self, need: Callable[[str, bool, str], None]) -> None:
        need("alinea_setpoint", 0 < self.alinea_setpoint <= 100, "must be in (0, 100] percent")
        need("alinea_gain", 0 < self.alinea_gain <= 10000, "must be in (0, 10000] veh/h per percent")
        # The loop's occupancy is summed over whole SUMO steps: a period that is not a whole
        # number of them would update at a drifting time.
        steps = self.alinea_period_s / self.sim_step
        need("alinea_period_s", 1 <= steps and abs(steps - round(steps)) < 1e-6 and self.alinea_period_s <= 3600,
             "must be a whole number of sim_step in [sim_step, 3600] s")
        top = 3600.0 / METER_GREEN_S
        need("alinea_max_rate", 0 < self.alinea_max_rate <= top, f"must be in (0, {top:g}] veh/h (one vehicle "
             f"per {METER_GREEN_S:g} s green)")
        # a red of at most an hour; a rate of 0 would close the ramp for good
        need("alinea_min_rate", 1 <= self.alinea_min_rate <= self.alinea_max_rate,
             "must be in [1, alinea_max_rate] veh/h")

    # --- traffic drawn per episode (sampling.py) ---
    def _specs(self) -> dict[str, sampling.Spec]:
        """The distribution specs this config holds, parsed; a spec in a field that cannot be
        sampled, or one that does not parse, raises ScenarioError naming the field."""
        specs = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if not sampling.is_spec(value) or f.name == "name":
                continue
            if f.name not in SAMPLED_FIELDS:
                raise ScenarioError(f.name, f"cannot be drawn per episode ({value!r}); the fields that can: "
                                            f"{', '.join(SAMPLED_FIELDS)}")
            try:
                specs[f.name] = sampling.parse(value, numeric=f.name != "inflow_process", options=INFLOW_PROCESSES)
            except sampling.SpecError as e:
                raise ScenarioError(f.name, str(e)) from None
        return specs

    def _check_draws(self, specs: dict[str, sampling.Spec]) -> None:
        """Every draw must be a valid config: the concrete config at each end of every spec (each
        field's valid range is an interval) is validated as any other; the spec's error names its
        field. The other fields take the validated (int/float-normalised) values of that config."""
        def concrete(**values: Any) -> ScenarioConfig:
            try:
                return dataclasses.replace(self, **values)
            except ScenarioError as e:
                if e.field not in specs:
                    raise
                message = str(e)[len(e.field) + 2:]
                raise ScenarioError(e.field, f"{specs[e.field].text} draws outside the field's range: {message}") \
                    from None

        first = concrete(**{k: s.candidates()[0] for k, s in specs.items()})
        for k, s in specs.items():
            for value in s.candidates()[1:]:
                concrete(**{**{j: t.candidates()[0] for j, t in specs.items()}, k: value})
        for f in fields(self):
            object.__setattr__(self, f.name, specs[f.name].text if f.name in specs else getattr(first, f.name))

    @property
    def sampled_fields(self) -> tuple[str, ...]:
        """The fields drawn per episode (empty for a config of fixed values)."""
        return tuple(k for k in SAMPLED_FIELDS if sampling.is_spec(getattr(self, k)))

    def extremes(self, name: str) -> tuple:
        """The values that bound a field's draws: its spec's ends (uniform) or options (choice), or
        its one value."""
        value = getattr(self, name)
        return self._specs()[name].candidates() if name in self.sampled_fields else (value,)

    def draw(self, seed: int) -> dict[str, Any]:
        """The sampled fields' values for the episode with traffic seed ``seed``: a function of the
        seed alone ({} if nothing is sampled)."""
        return {k: s.draw(sampling.unit(seed, k)) for k, s in self._specs().items()}

    def for_episode(self, seed: int) -> ScenarioConfig:
        """The concrete config of the episode with traffic seed ``seed``: the drawn values, that seed."""
        return dataclasses.replace(self, seed=seed, **self.draw(seed))

    # --- derived quantities ---
    @property
    def control_dt(self) -> float:
        """Seconds of simulated time per control step."""
        return self.sim_step * self.sims_per_step

    @property
    def episode_seconds(self) -> float:
        return self.horizon * self.control_dt

    @property
    def av_inflow(self) -> float:
        """AVs per hour on the highway (Flow: RL_PENETRATION * FLOW_RATE)."""
        return self.highway_inflow * self.av_share

    @property
    def human_highway_inflow(self) -> float:
        return self.highway_inflow * (1.0 - self.av_share)

    @property
    def total_edge_length(self) -> float:
        """Sum of the normal edges (internal lanes excluded): the highway's entrance edge, then
        per merge the pre-merge, post-merge, ramp and ramp entrance edges."""
        return (self.inflow_edge_length + self.ramps * (self.inflow_edge_length + self.pre_merge_length
                                                        + self.merge_length + self.post_merge_length))

    def network_params(self) -> dict[str, float]:
        """The fields the net file depends on (they key the netconvert cache)."""
        params = {k: getattr(self, k) for k in
                  ("pre_merge_length", "post_merge_length", "merge_length", "inflow_edge_length",
                   "speed_limit")}
        # Only a multi-ramp network names its ramps: Flow's single merge keeps the cache keys it
        # had before the field existed.
        if self.ramps != 1:
            params["ramps"] = self.ramps
        # as the ramps: a light at every ramp's entrance node only where metering is on
        if self.ramp_metering != "off":
            params["ramp_metering"] = self.ramp_metering
        return params

    def traffic_params(self) -> dict[str, Any]:
        """The fields the route/additional files depend on (with the network, the file cache key)."""
        params = {k: getattr(self, k) for k in
                  ("highway_inflow", "av_share", "ramp_inflow", "initial_vehicles",
                   "depart_speed_highway", "depart_speed_ramp", "sim_step")}
        # as the ramps in network_params: Flow's periodic inflows keep the cache keys they had
        if self.inflow_process != "periodic":
            params["inflow_process"] = self.inflow_process
        # the additional file holds the meters' induction loops; their parameters are read by the
        # controller at run time and do not fork the cache
        if self.ramp_metering != "off":
            params["ramp_metering"] = self.ramp_metering
        return params

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> ScenarioConfig:
        """A validated copy with some fields changed; unknown fields raise ScenarioError."""
        _check_known(changes)
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ScenarioConfig:
        _check_known(data)
        return cls(**data)


_FIELDS = tuple(f.name for f in fields(ScenarioConfig))


def _check_known(changes: dict[str, Any]) -> None:
    for key in changes:
        if key not in _FIELDS:
            raise ScenarioError(key, f"unknown scenario field; known fields: {', '.join(_FIELDS)}")


# Flow's benchmark definitions (flow/benchmarks/merge{0,1,2}.py): FLOW_RATE 2000 on the highway,
# RL_PENETRATION 0.1 / 0.25 / 0.333, NUM_RL 5 / 13 / 17, 100 veh/h of humans on the ramp.
SCENARIOS: dict[str, ScenarioConfig] = {
    "merge0": ScenarioConfig(name="merge0", av_share=0.1, num_rl=5),
    "merge1": ScenarioConfig(name="merge1", av_share=0.25, num_rl=13),
    "merge2": ScenarioConfig(name="merge2", av_share=0.333, num_rl=17),
}


# Flow's merge repeated along one highway with merge2's inflows: every ramp copies merge2's
# (100 veh/h of humans), the AV share of the highway inflow rises, and the AVs on the road at once
# come to about 2x, 4x and 8x merge2's (docs/networks.md, "The dense presets";
# tests/test_dense_presets.py). num_rl, the padded MLP baseline's slots, is the most AVs seen
# at once under IDM (seeds 0-9), as Flow's NUM_RL is for merge0-2.
DENSE_SCENARIOS: dict[str, ScenarioConfig] = {
    "merge2-x2": SCENARIOS["merge2"].replace(name="merge2-x2", ramps=2, av_share=0.435, num_rl=36),
    "merge2-x4": SCENARIOS["merge2"].replace(name="merge2-x4", ramps=4, av_share=0.56, num_rl=79),
    "merge2-x8": SCENARIOS["merge2"].replace(name="merge2-x8", ramps=8, av_share=0.75, num_rl=166),
}


# merge2 with twice its AV share on Flow's one merge: twice its AVs on the road at once (26.9
# against 13.4 on average under IDM, seeds 0-9, `avfleet baseline --episodes 10`; at most 33).
SHARE_VARIANTS: dict[str, ScenarioConfig] = {
    "merge2-share2x": SCENARIOS["merge2"].replace(name="merge2-share2x", av_share=0.667, num_rl=33),
}

# Random traffic on merge2's road (docs/scenario.md, "Random traffic"): every episode draws from its
# seed an AV share in [0.1, 0.4] and both inflows within +-15% of Flow's, and inserts them as Poisson
# arrivals. num_rl: the most AVs at once under IDM at the densest draw (0.4 of 2300 veh/h, seeds 0-9).
RANDOM_SCENARIOS: dict[str, ScenarioConfig] = {
    "merge2-random": SCENARIOS["merge2"].replace(
        name="merge2-random", inflow_process="poisson", av_share="uniform:0.1:0.4",
        highway_inflow="uniform:1700:2300", ramp_inflow="uniform:85:115", num_rl=33),
}

# Every scenario known by name: what get_scenario and the commands' --scenario take.
NAMED_SCENARIOS: dict[str, ScenarioConfig] = SCENARIOS | DENSE_SCENARIOS | SHARE_VARIANTS | RANDOM_SCENARIOS

# The scenario every command runs unless told otherwise (the bundled default policy's).
DEFAULT_SCENARIO = "merge2"


def get_scenario(scenario: str | ScenarioConfig, /, **overrides: Any) -> ScenarioConfig:
    """One of NAMED_SCENARIOS (or a given config) with validated overrides, e.g.
    horizon=100, seed=3. (``scenario`` is positional-only so that ``name=...`` can rename a variant.)"""
    if isinstance(scenario, ScenarioConfig):
        base = scenario
    else:
        if scenario not in NAMED_SCENARIOS:
            raise ScenarioError("scenario", f"unknown scenario {scenario!r}; known: {', '.join(NAMED_SCENARIOS)}")
        base = NAMED_SCENARIOS[scenario]
    return base.replace(**overrides)
