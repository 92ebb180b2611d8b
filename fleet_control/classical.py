"""Rule-based AV controllers that drive wherever a policy drives: the FollowerStopper and the PI
controller with saturation (Stern et al. 2018, arXiv 1705.01693), and the bounded IDM, the humans'
own driver model computed by the AV from what it observes and acted through the AV's bounds (what a
policy that learned to drive like IDM can do at most).

    spec = parse_spec("follower-stopper:v_des=12")     # or "pi-saturation", or a .toml/.json file
    spec.policy_hash                                   # 16 hex digits, what results and AccelCmd carry
    driver = RuleController(spec, road_of(sim))        # in place of a Policy
    rule = driver.vehicle()                            # one vehicle's state (new vehicle: new state)
    accel = rule.act(own_features)                     # m/s^2, within the road's action bounds

Every controller commands a speed from what the AV itself observes (docs/controllers.md has the
equations): its speed v, its leader's speed and the bumper-to-bumper gap to it. The observation
(merge_scenario.observation) carries the leader's speed as a difference and the gap divided by
the network length L, so ``sensed`` adds v back and multiplies by L; without a leader the
observation says a leader at 30 m/s, L metres ahead, which every controller reads as a free road.
The commanded speed becomes the acceleration that reaches it in one control step,
a = (v_cmd - v) / dt, clipped to the action bounds.

A spec names a controller and its parameters; its hash is over the controller and every
parameter (defaults included), so ``follower-stopper`` and a file saying ``v_des = 15`` are the
same controller with the same hash. A spec file may carry a ``[tuned]`` table (how it was found);
results record it, the hash does not.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

from fleet_policy import idm_base
from merge_scenario.config import IDM_ACCEL, IDM_DECEL, IDM_DELTA, IDM_TAU, MIN_GAP
from merge_scenario.observation import FEATURE_NAMES, SPEED_SCALE

if TYPE_CHECKING:
    from merge_scenario import MergeSimulation, ScenarioConfig

FORMAT = "avfleet-controller"
HASH_CHARS = 16  # as a policy's short hash (fleet_policy.serialise)
SPEC_SUFFIXES = (".toml", ".json")
FILE_KEYS = ("controller", "params", "tuned")


class ControllerSpecError(ValueError):
    """A controller spec that cannot drive; the message is one line naming the problem."""


class Param(NamedTuple):
    default: float
    low: float   # inclusive
    high: float  # inclusive
    unit: str
    meaning: str


def _check_follower_stopper(p: Mapping[str, float]) -> None:
    if not p["dx1_0"] < p["dx2_0"] < p["dx3_0"]:
        raise ControllerSpecError(f"follower-stopper: needs dx1_0 < dx2_0 < dx3_0, got {p['dx1_0']:g}, "
                                  f"{p['dx2_0']:g}, {p['dx3_0']:g}")
    # The bands keep their order at every closing speed only if the curvature 1/(2 d_k) does not shrink with k.
    if not p["d1"] >= p["d2"] >= p["d3"]:
        raise ControllerSpecError(f"follower-stopper: needs d1 >= d2 >= d3, got {p['d1']:g}, {p['d2']:g}, "
                                  f"{p['d3']:g}")


def _check_pi_saturation(p: Mapping[str, float]) -> None:
    if not p["g_l"] < p["g_u"]:
        raise ControllerSpecError(f"pi-saturation: needs g_l < g_u, got {p['g_l']:g} and {p['g_u']:g}")


# The paper's values are the defaults (Stern et al. 2018; Flow ships the same ones), except the
# FollowerStopper's desired speed, which the paper sets per experiment (Flow's default is 15 m/s).
# The bounded IDM's defaults are the scenario's vehicle type (merge_scenario.config), the desired
# speed every vehicle's maxSpeed.
KINDS: dict[str, tuple[dict[str, Param], Any]] = {  # kind -> (its parameters, a check across them or None)
    "follower-stopper": ({
        "v_des": Param(15.0, 0.0, 40.0, "m/s", "desired speed r"),
        "dx1_0": Param(4.5, 0.0, 100.0, "m", "gap of band 1 (command 0 below it) at zero closing speed"),
        "dx2_0": Param(5.25, 0.0, 100.0, "m", "gap of band 2 at zero closing speed"),
        "dx3_0": Param(6.0, 0.0, 100.0, "m", "gap of band 3 (command r above it) at zero closing speed"),
        "d1": Param(1.5, 0.01, 10.0, "m/s^2", "deceleration that shapes band 1"),
        "d2": Param(1.0, 0.01, 10.0, "m/s^2", "deceleration that shapes band 2"),
        "d3": Param(0.5, 0.01, 10.0, "m/s^2", "deceleration that shapes band 3"),
    }, _check_follower_stopper),
    "pi-saturation": ({
        "window_s": Param(38.0, 0.0, 3600.0, "s", "the own speed is averaged over the last window_s"),
        "v_catch": Param(1.0, 0.0, 10.0, "m/s", "speed added to the average when the gap is large"),
        "g_l": Param(7.0, 0.0, 200.0, "m", "gap below which nothing is added"),
        "g_u": Param(30.0, 0.0, 500.0, "m", "gap above which all of v_catch is added"),
        "gamma": Param(2.0, 0.01, 100.0, "m", "width of the saturation ramp above the safe gap"),
    }, _check_pi_saturation),
    "bounded-idm": ({
        "v0": Param(SPEED_SCALE, 1.0, 40.0, "m/s", "desired speed"),
        "T": Param(IDM_TAU, 0.0, 10.0, "s", "desired time headway"),
        "s0": Param(MIN_GAP, 0.0, 20.0, "m", "gap kept at a standstill"),
        "a": Param(IDM_ACCEL, 0.1, 10.0, "m/s^2", "maximum acceleration"),
        "b": Param(IDM_DECEL, 0.1, 10.0, "m/s^2", "comfortable deceleration"),
        "delta": Param(IDM_DELTA, 1.0, 10.0, "", "acceleration exponent"),
    }, None),  # its ranges are all it needs: positive a, b, v0 and delta
}


def _number(kind: str, name: str, value: Any) -> float:
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise ControllerSpecError(f"{kind}: {name}={value!r} is not a number") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ControllerSpecError(f"{kind}: {name} must be a finite number, got {value!r}")
    p = KINDS[kind][0][name]
    if not p.low <= value <= p.high:
        raise ControllerSpecError(f"{kind}: {name} must be in [{p.low:g}, {p.high:g}] {p.unit}, got {value:g}")
    return float(value)


@dataclass(frozen=True)
class ControllerSpec:
    """A rule-based controller and every one of its parameters (validated); ``tuned``: how it was found."""

    kind: str
    params: Mapping[str, float]
    tuned: Mapping[str, Any] = field(default_factory=dict)
    source: str = ""  # what it was parsed from: the spec text or the file

    @classmethod
    def build(cls, kind: str, params: Mapping[str, Any] | None = None, tuned: Mapping[str, Any] | None = None,
              source: str = "") -> ControllerSpec:
        if kind not in KINDS:
            raise ControllerSpecError(f"unknown controller {kind!r}; known: {', '.join(KINDS)} "
                                      "(or a .toml/.json spec file)")
        table, check = KINDS[kind]
        given = dict(params or {})
        unknown = sorted(set(given) - set(table))
        if unknown:
            raise ControllerSpecError(f"{kind}: unknown parameter {unknown[0]!r}; it has {', '.join(table)}")
        values = {name: _number(kind, name, given[name]) if name in given else p.default
                  for name, p in table.items()}
        if check is not None:
            check(values)
        return cls(kind, values, dict(tuned or {}), source or kind)

    @property
    def content_hash(self) -> str:
        """SHA-256 of the canonical JSON of the controller and its parameters (not ``tuned``)."""
        canon = json.dumps({"format": FORMAT, "controller": self.kind, "params": dict(self.params)},
                           sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canon.encode()).hexdigest()

    @property
    def policy_hash(self) -> str:
        return self.content_hash[:HASH_CHARS]

    def describe(self) -> str:
        """The inline spec of every parameter: parsing it gives this controller again."""
        return f"{self.kind}:" + ",".join(f"{k}={v!r}" for k, v in self.params.items())

    def changed(self) -> dict[str, float]:
        """The parameters that differ from the paper's defaults."""
        table = KINDS[self.kind][0]
        return {k: v for k, v in self.params.items() if v != table[k].default}

    def to_toml(self, comment: str = "") -> str:
        """The spec as a file ``parse_spec`` reads back (the same hash)."""
        lines = [f"# {line}" for line in comment.splitlines()] + [f"controller = {json.dumps(self.kind)}", "",
                                                                  "[params]"]
        lines += [f"{k} = {v!r}" for k, v in self.params.items()]
        if self.tuned:
            lines += ["", "[tuned]"] + [f"{k} = {_toml_value(v)}" for k, v in self.tuned.items()]
        return "\n".join(lines) + "\n"


def _toml_value(v: Any) -> str:
    """Strings, numbers, booleans and flat lists of them: what a ``[tuned]`` table holds."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"a [tuned] value must be a string, number, boolean or list, got {type(v).__name__}")


def is_spec(text: str) -> bool:
    """Whether ``text`` names a controller (a kind, with or without parameters, or a spec file)
    rather than a policy checkpoint."""
    text = text.strip()
    return text.partition(":")[0] in KINDS or text.endswith(SPEC_SUFFIXES)


def parse_spec(text: str) -> ControllerSpec:
    """``KIND``, ``KIND:NAME=VALUE,...`` or the path of a .toml/.json spec file; ControllerSpecError."""
    text = text.strip()
    if not text:
        raise ControllerSpecError("empty controller spec; e.g. follower-stopper:v_des=12 or pi-saturation")
    if text.endswith(SPEC_SUFFIXES):
        return read_spec(Path(text))
    kind, sep, rest = text.partition(":")
    params: dict[str, str] = {}
    if sep and not rest.strip():
        raise ControllerSpecError(f"{text!r}: no parameters after ':'")
    for part in rest.split(",") if sep else []:
        name, eq, value = (s.strip() for s in part.partition("="))
        if not (name and eq and value):
            raise ControllerSpecError(f"{text!r}: {part.strip()!r} is not NAME=VALUE")
        if name in params:
            raise ControllerSpecError(f"{text!r}: {name} is given twice")
        params[name] = value
    return ControllerSpec.build(kind, params, source=text)


def read_spec(path: Path) -> ControllerSpec:
    """A spec file: ``controller = "KIND"``, a ``[params]`` table and an optional ``[tuned]`` table
    (TOML), or the same keys as a JSON object."""
    try:
        raw = path.read_text()
    except OSError as e:
        raise ControllerSpecError(f"{path}: {e.strerror}") from None
    try:
        data = json.loads(raw) if path.suffix == ".json" else tomllib.loads(raw)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
        raise ControllerSpecError(f"{path}: not valid {path.suffix[1:].upper()}: {str(e).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise ControllerSpecError(f"{path}: must hold an object with {', '.join(FILE_KEYS)}")
    unknown = sorted(set(data) - set(FILE_KEYS))
    if unknown:
        raise ControllerSpecError(f"{path}: unknown key {unknown[0]!r}; a spec file has {', '.join(FILE_KEYS)}")
    if not isinstance(data.get("controller"), str):
        raise ControllerSpecError(f"{path}: needs controller = one of {', '.join(KINDS)}")
    for key in ("params", "tuned"):
        if not isinstance(data.get(key, {}), dict):
            raise ControllerSpecError(f"{path}: {key} must be a table")
    try:
        return ControllerSpec.build(data["controller"], data.get("params"), data.get("tuned"), source=str(path))
    except ControllerSpecError as e:
        raise ControllerSpecError(f"{path}: {e}") from None


# ---------------------------------------------------------------------------------------------
# Driving


@dataclass(frozen=True)
class Road:
    """What a controller needs of the scenario to read observations and to act: the network length
    L the gaps are divided by, the seconds per control step, and the action bounds."""

    network_length: float
    control_dt: float
    accel_bounds: tuple[float, float]


def road_of(sim: MergeSimulation) -> Road:
    """The road of a built ``MergeSimulation``."""
    from merge_scenario import ACCEL_BOUNDS

    return Road(float(sim.network_length), float(sim.cfg.control_dt), tuple(ACCEL_BOUNDS))


def road_for(cfg: ScenarioConfig) -> Road:
    """The road of a scenario config, without starting SUMO (what a controller node uses: 25 ms,
    against 0.4 s to import libsumo). tests/test_classical.py checks it equals ``road_of``."""
    from merge_scenario import ACCEL_BOUNDS, network

    info = network.network_info(str(network.scenario_files(cfg).net))
    return Road(float(info.feature_length), float(cfg.control_dt), tuple(ACCEL_BOUNDS))


_SPEED, _LEAD_DIFF, _LEAD_GAP = (FEATURE_NAMES.index(n) for n in ("speed", "lead_speed_diff", "lead_gap"))


class Sensed(NamedTuple):
    v: float       # own speed (m/s)
    v_lead: float  # leader's speed (m/s)
    gap: float     # bumper-to-bumper gap to the leader (m)


def sensed(features: Sequence[float], network_length: float) -> Sensed:
    """Own speed, leader speed and gap from the AV's own features (FEATURE_NAMES order)."""
    v = float(features[_SPEED]) * SPEED_SCALE
    return Sensed(v, v + float(features[_LEAD_DIFF]) * SPEED_SCALE, float(features[_LEAD_GAP]) * network_length)


def follower_stopper_speed(p: Mapping[str, float], v: float, v_lead: float, gap: float) -> float:
    """The FollowerStopper's commanded speed: 0, a ramp to the leader's speed, a ramp to r, or r, by the gap's band."""
    dv_minus = min(v_lead - v, 0.0)
    dx1 = p["dx1_0"] + dv_minus ** 2 / (2 * p["d1"])
    dx2 = p["dx2_0"] + dv_minus ** 2 / (2 * p["d2"])
    dx3 = p["dx3_0"] + dv_minus ** 2 / (2 * p["d3"])
    r = p["v_des"]
    v_follow = min(max(v_lead, 0.0), r)
    if gap <= dx1:
        return 0.0
    if gap <= dx2:
        return v_follow * (gap - dx1) / (dx2 - dx1)
    if gap <= dx3:
        return v_follow + (r - v_follow) * (gap - dx2) / (dx3 - dx2)
    return r


def idm_acceleration(p: Mapping[str, float], v: float, v_lead: float, gap: float) -> float:
    """IDM's acceleration under the bounded IDM's parameters ``p`` (fleet_policy.idm_base.idm: the
    formula the 'idm' action mean computes too); a gap below idm_base.GAP_FLOOR is read as it."""
    return idm_base.idm(v, v - v_lead, max(gap, idm_base.GAP_FLOOR), p["v0"], p["T"], p["s0"], p["a"], p["b"],
                        p["delta"], lambda x: max(x, 0.0))


class PIState:
    """The PI controller with saturation for one vehicle: its speed history and its last command."""

    # The safe gap Δx_s = max(SAFE_TIME * Δv, SAFE_MIN): the paper's 2 s and 4 m.
    SAFE_TIME, SAFE_MIN = 2.0, 4.0

    def __init__(self, p: Mapping[str, float], control_dt: float):
        self.p = p
        self.history: deque[float] = deque(maxlen=max(1, round(p["window_s"] / control_dt)))
        self.v_cmd: float | None = None

    def speed(self, v: float, v_lead: float, gap: float) -> float:
        """This step's commanded speed; updates the state (the speed history and the last command)."""
        p = self.p
        self.history.append(v)
        u = sum(self.history) / len(self.history)
        v_target = u + p["v_catch"] * min(max((gap - p["g_l"]) / (p["g_u"] - p["g_l"]), 0.0), 1.0)
        safe_gap = max(self.SAFE_TIME * (v_lead - v), self.SAFE_MIN)
        alpha = min(max((gap - safe_gap) / p["gamma"], 0.0), 1.0)
        beta = 1.0 - 0.5 * alpha
        # Before its first command a vehicle was doing its own speed (Flow starts at 0, which
        # would brake every newly bound AV towards a stop at its first step).
        previous = v if self.v_cmd is None else self.v_cmd
        self.v_cmd = beta * (alpha * v_target + (1.0 - alpha) * v_lead) + (1.0 - beta) * previous
        return self.v_cmd


class VehicleRule:
    """One vehicle driven by a rule-based controller: ``act`` once per control step."""

    def __init__(self, spec: ControllerSpec, road: Road):
        self.spec, self.road = spec, road
        self._pi = PIState(spec.params, road.control_dt) if spec.kind == "pi-saturation" else None

    def command(self, s: Sensed) -> float:
        if self._pi is not None:
            return self._pi.speed(*s)
        if self.spec.kind == "bounded-idm":  # the speed that IDM's acceleration reaches in one step
            return s.v + idm_acceleration(self.spec.params, *s) * self.road.control_dt
        return follower_stopper_speed(self.spec.params, *s)

    def act(self, features: Sequence[float]) -> float:
        s = sensed(features, self.road.network_length)
        lo, hi = self.road.accel_bounds
        return min(max((self.command(s) - s.v) / self.road.control_dt, lo), hi)


class _Features(NamedTuple):
    feature_names: tuple[str, ...]


class RuleController:
    """A spec on a road: what drives in place of a ``Policy`` (the same ``policy_hash``, ``arch``,
    ``training`` and ``obs_spec.feature_names``); ``vehicle()`` is one vehicle's fresh state."""

    obs_spec = _Features(tuple(FEATURE_NAMES))

    def __init__(self, spec: ControllerSpec, road: Road):
        self.spec, self.road = spec, road
        self.policy_hash = spec.policy_hash

    @property
    def arch(self) -> str:
        return self.spec.kind

    @property
    def training(self) -> dict[str, Any]:
        """What results record of it (where a policy's training metadata goes)."""
        return {"controller": self.spec.describe(), **({"tuned": dict(self.spec.tuned)} if self.spec.tuned else {})}

    def vehicle(self) -> VehicleRule:
        return VehicleRule(self.spec, self.road)
