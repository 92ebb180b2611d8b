"""Ramp metering by ALINEA (merge_scenario/metering.py): the update rule by hand, then on real SUMO
the light, the ramp's flow under it, the loop's occupancy against SUMO's own E1 output, the fields'
validation and the default scenarios' files untouched."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import libsumo
import pytest
from test_scenario_dense import MERGE2_FILES, MERGE2_KEY

from merge_scenario import MergeSimulation, ScenarioError, get_scenario, network
from merge_scenario.config import METER_GREEN_S, SCENARIOS
from merge_scenario.metering import LoopOccupancy, alinea_rate, green_at

# Every test of this module builds into a cache of the session's own (conftest.py).
pytestmark = pytest.mark.usefixtures("cache_dir")


# ----------------------------------------------------------------------------- by hand
def test_alinea_update_by_hand_and_clipped():
    # r = r_prev + K_R (o* - o): set point 15 %, gain 70 veh/h per %, rates clipped to [180, 1800]
    step = [alinea_rate(r, o, 15.0, 70.0, 180.0, 1800.0) for r, o in
            [(1000.0, 20.0), (1000.0, 15.0), (1000.0, 12.5), (300.0, 40.0), (1700.0, 0.0)]]
    assert step == [650.0, 1000.0, 1175.0, 180.0, 1800.0]
    # a run of periods: each rate is the last one's plus the gain times the error, until a bound
    rate, rates = 1800.0, []
    for o in (10.0, 25.0, 25.0, 25.0, 5.0):
        rate = alinea_rate(rate, o, 15.0, 70.0, 180.0, 1800.0)
        rates.append(rate)
    assert rates == [1800.0, 1100.0, 400.0, 180.0, 880.0]


def test_one_vehicle_per_green():
    # 360 veh/h: a 10 s cycle, green for its first METER_GREEN_S (2 s)
    assert METER_GREEN_S == 2.0
    assert [green_at(360.0, t) for t in (0.0, 1.5, 2.0, 5.0, 9.5)] == [True, True, False, False, False]
    assert all(green_at(1800.0, t) for t in (0.0, 1.9, 2.0, 100.0))  # 3600/1800 s cycle: always green


def test_loop_occupancy_by_hand():
    loop = LoopOccupancy("x", 0.0)
    loop.record([("a", 5.0, 1.0, 2.0, "human"), ("b", 5.0, 8.0, -1.0, "human")])  # b still on the loop
    loop.record([("b", 5.0, 8.0, 11.0, "human")])                                # b left at 11 s
    # [0, 10): a 1 s, b 2 s -> 30 %; [10, 20): b's last 1 s -> 10 %; then nobody
    assert loop.close_window(10.0) == pytest.approx(30.0)
    assert loop.close_window(20.0) == pytest.approx(10.0)
    assert loop.close_window(25.0) == 0.0


# ----------------------------------------------------------------------------- fields
@pytest.mark.parametrize("field,value", [
    ("ramp_metering", "yes"), ("ramp_metering", 1), ("alinea_setpoint", 0), ("alinea_setpoint", 101),
    ("alinea_gain", -70), ("alinea_gain", "70"), ("alinea_period_s", 0), ("alinea_period_s", 30.25),
    ("alinea_period_s", 7200), ("alinea_max_rate", 1801), ("alinea_max_rate", 0), ("alinea_min_rate", 0),
    ("alinea_min_rate", 1900),
])
def test_bad_metering_parameters_name_the_field(field, value):
    with pytest.raises(ScenarioError) as err:
        get_scenario("merge2", **({"ramp_metering": "alinea"} | {field: value}))
    assert err.value.field == field


def test_default_scenarios_keep_their_files():
    """Metering off is Flow's network: same keys, same files byte for byte as before the field."""
    cfg = SCENARIOS["merge2"]
    assert cfg.ramp_metering == "off"
    assert "ramp_metering" not in cfg.network_params() and "ramp_metering" not in cfg.traffic_params()
    metered = cfg.replace(ramp_metering="alinea")
    assert network.network_key(metered) != network.network_key(cfg)
    # the controller's parameters are read at run time: they do not fork the cache
    assert network.files_key(metered) == network.files_key(metered.replace(alinea_setpoint=8, alinea_gain=35))
    if network.sumo_version() != "1.28.0":
        pytest.skip(f"the reference hashes are SUMO 1.28.0's, this is {network.sumo_version()}")
    # test_scenario_dense checks merge2's files byte for byte against these hashes
    assert network.files_key(cfg) == MERGE2_KEY and "merge.net.xml" in MERGE2_FILES
    assert 'type="traffic_light"' not in network.nodes_xml(cfg) and "inductionLoop" not in network.vtypes_xml(cfg)


# ----------------------------------------------------------------------------- real SUMO
def run_watching_the_ramp(cfg) -> tuple[set[str], list[tuple[float, str]], MergeSimulation]:
    """IDM episode; the ramp vehicles seen past the light (on `bottom` or later) and the light's
    state after every control step. Returns the closed simulation (its meters are kept)."""
    passed, states = set(), []
    with MergeSimulation(cfg) as sim:
        sim.reset(cfg.seed)
        while not sim.done:
            res = sim.step(None)
            for edge in ("bottom", "center"):
                passed |= {v for v in libsumo.edge.getLastStepVehicleIDs(edge) if v.startswith("human_ramp")}
            states.append((res.time, libsumo.trafficlight.getRedYellowGreenState("bottom")))
        meters = sim._episode().meters
    return passed, states, meters


def test_ramp_flow_follows_the_metered_rate():
    """A busy ramp (900 veh/h) metered at a fixed 60 veh/h (one green each 60 s) lets one or two
    vehicles through per green; at the highest rate the light never turns red."""
    base = get_scenario("merge2", horizon=300, ramp_inflow=900, seed=3, ramp_metering="alinea")
    slow, slow_states, _ = run_watching_the_ramp(base.replace(alinea_min_rate=60, alinea_max_rate=60))
    free, free_states, _ = run_watching_the_ramp(base.replace(alinea_min_rate=1800))
    assert {s for _, s in free_states} == {"G"}
    # green for the first 2 s of each 60 s cycle: at the ends of control steps 1 s apart, green at
    # t = 60k + 1 (the state set after the step ending at 60k + 1 is its cycle's green) and red after
    for t, state in slow_states:
        assert state == ("G" if t % 60 < METER_GREEN_S else "r"), (t, state)
    greens = sum(1 for t, s in slow_states if s == "G" and t % 60 == 0)
    assert greens == 5  # t = 60, 120, 180, 240, 300 (and t = 0 before the first step)
    assert 1 <= len(slow) <= 2 * (greens + 1)
    assert len(free) > 5 * len(slow)


def test_occupancy_is_sumos_own_e1_output(tmp_path):
    """The meter's occupancy of each period equals what SUMO writes for an E1 loop at the same place
    over the same intervals; ALINEA's rates follow from them by the update rule."""
    cfg = get_scenario("merge2", inflow_process="poisson", horizon=240, seed=100, ramp_metering="alinea",
                       alinea_period_s=30, alinea_setpoint=10, alinea_gain=70)
    files = network.scenario_files(cfg)
    out = tmp_path / "e1.xml"
    extra = tmp_path / "e1.add.xml"
    extra.write_text(f'<additional><inductionLoop id="check" lane="center_0" pos="{network.METER_LOOP_POS}" '
                     f'period="30" file="{out}"/></additional>\n')
    with MergeSimulation(cfg, sumo_args=("--additional-files", f"{files.additional},{extra}")) as sim:
        sim.run_episode(None)
        log = list(sim._episode().meters.meters[0].log)
    sumo = [(float(i.get("end")), float(i.get("occupancy"))) for i in ET.parse(out).getroot().iter("interval")]
    assert [t for t, _, _ in log] == [t for t, _ in sumo] == [30.0 * k for k in range(1, 9)]
    assert [round(o, 2) for _, o, _ in log] == pytest.approx([o for _, o in sumo], abs=0.006)
    assert any(o > 0 for _, o, _ in log)
    rate = cfg.alinea_max_rate
    for _, o, r in log:
        rate = alinea_rate(rate, o, 10, 70, cfg.alinea_min_rate, cfg.alinea_max_rate)
        assert r == pytest.approx(rate)
    assert min(r for _, _, r in log) < cfg.alinea_max_rate  # the meter did meter
