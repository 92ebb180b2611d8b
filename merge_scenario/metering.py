"""Ramp metering by ALINEA (Papageorgiou, Hadj-Salem, Blosseville 1991), an infrastructure controller.

Every control period T the metered rate of each ramp is

    r(k) = clip(r(k-1) + K_R * (o* - o(k)), r_min, r_max)        (veh/h)

with o(k) the occupancy (%) over the last period of an induction loop on the merge's downstream
edge, o* the set point and K_R the gain (the scenario's ``alinea_*`` fields). A traffic light at
the ramp's entrance node enforces r with one vehicle per green: a green of METER_GREEN_S s every
3600/r s (red for the rest), so at r = 3600/METER_GREEN_S the light stays green.

The occupancy is summed from the loop's per-step vehicle data (entry and leave times), as SUMO's own
E1 output computes it; libsumo's ``getLastIntervalOccupancy`` leaves out a vehicle that is on the
loop at an interval's end, which SUMO's file output counts (tests compare with that file).

MergeSimulation drives one RampMeter per ramp after every SUMO step; nothing here depends on the
AVs' controller, so IDM, a policy or a rule-based controller all run under the same meter.
"""

from __future__ import annotations

from collections.abc import Iterable
from types import ModuleType

from . import network
from .config import METER_GREEN_S, ScenarioConfig

GREEN, RED = "G", "r"  # the light's one link: the ramp's entrance lane onto the ramp
# Speed-mode bit that makes a vehicle stop at a red light: the benchmark's speed mode 9 lacks it
# (measured: every ramp vehicle drove through a red), so a metered ramp's vehicles get it added.
OBEY_RED_LIGHT = 16


def alinea_rate(previous: float, occupancy: float, setpoint: float, gain: float, low: float, high: float) -> float:
    """ALINEA's update: the rate (veh/h) after a period whose loop occupancy was ``occupancy`` (%)."""
    rate = previous + gain * (setpoint - occupancy)
    return low if rate < low else high if rate > high else rate


def green_at(rate: float, since_cycle_start: float) -> bool:
    """One vehicle per green: green for the first METER_GREEN_S s of every 3600/rate s cycle."""
    return since_cycle_start < METER_GREEN_S or 3600.0 / rate <= METER_GREEN_S


class LoopOccupancy:
    """The occupancy (%) of one induction loop over a window, from its per-step vehicle data."""

    def __init__(self, loop_id: str, start: float):
        self.loop_id = loop_id
        self.start = start
        self._spans: dict[str, list[float]] = {}  # vehicle -> [entry time, leave time or -1 while on it]

    def record(self, vehicle_data: Iterable[tuple]) -> None:
        """Add one SUMO step's getVehicleData rows (id, length, entry, leave, type)."""
        for vid, _, entry, leave, _ in vehicle_data:
            span = self._spans.setdefault(vid, [entry, leave])
            span[1] = leave

    def close_window(self, end: float) -> float:
        """The occupancy of [start, end) in percent; the next window starts at ``end``."""
        start = self.start
        busy = 0.0
        for entry, leave in self._spans.values():
            busy += max(0.0, min(leave if leave >= 0 else end, end) - max(entry, start))
        # a vehicle still on the loop carries on into the next window
        self._spans = {v: s for v, s in self._spans.items() if s[1] < 0 or s[1] > end}
        self.start = end
        return 100.0 * busy / (end - start)


class RampMeter:
    """ALINEA at one merge: its loop, its light, the rate now and every period's (time, o, r)."""

    def __init__(self, cfg: ScenarioConfig, merge: network.Merge, libsumo: ModuleType):
        self.cfg = cfg
        self.light = network.meter_light_id(merge)
        self.loop = LoopOccupancy(network.meter_loop_id(merge), 0.0)
        self._loops = libsumo.inductionloop
        self._lights = libsumo.trafficlight
        self.rate = cfg.alinea_max_rate  # no measurement yet: the light starts green
        self.cycle_start = 0.0
        self.next_update = cfg.alinea_period_s
        self.state = ""
        self.log: list[tuple[float, float, float]] = []  # (time, occupancy %, new rate veh/h)
        self._show(0.0)

    def after_step(self, time: float) -> None:
        """Read the loop; at the end of a period set the new rate; switch the light for the next step."""
        self.loop.record(self._loops.getVehicleData(self.loop.loop_id))
        if time >= self.next_update - 1e-9:
            self._update(time)
        self._show(time)

    def _update(self, time: float) -> None:
        cfg = self.cfg
        occupancy = self.loop.close_window(time)
        self.rate = alinea_rate(self.rate, occupancy, cfg.alinea_setpoint, cfg.alinea_gain,
                                cfg.alinea_min_rate, cfg.alinea_max_rate)
        self.next_update = time + cfg.alinea_period_s
        self.log.append((time, occupancy, self.rate))

    def _show(self, time: float) -> None:
        if time - self.cycle_start >= 3600.0 / self.rate - 1e-9:
            self.cycle_start = time  # a new cycle opens with its green
        state = GREEN if green_at(self.rate, time - self.cycle_start) else RED
        if state != self.state:
            self._lights.setRedYellowGreenState(self.light, state)
            self.state = state


class MeterBank:
    """The ramp meters of one episode (one per merge), or None for a scenario without metering."""

    def __init__(self, cfg: ScenarioConfig, libsumo: ModuleType):
        ms = network.merges(cfg.ramps)
        self.meters = [RampMeter(cfg, m, libsumo) for m in ms]
        # The routes that cross a meter's light: the ramps' own (an initial vehicle on a ramp's
        # entrance edge takes it too; one placed past the light, on the ramp, does not).
        self.metered_routes = frozenset(m.route for m in ms)
        self._route_of = libsumo.vehicle.getRouteID

    @classmethod
    def of(cls, cfg: ScenarioConfig, libsumo: ModuleType) -> MeterBank | None:
        return cls(cfg, libsumo) if cfg.ramp_metering == "alinea" else None

    def speed_mode(self, vid: str, speed_mode: int) -> int:
        """The speed mode for a departing vehicle: a metered ramp's vehicles stop at the red."""
        return speed_mode | OBEY_RED_LIGHT if self._route_of(vid) in self.metered_routes else speed_mode

    def after_step(self, time: float) -> None:
        for meter in self.meters:
            meter.after_step(time)
