"""`avfleet check`: the targets' table from the committed checks byte for byte, bad input refused
before anything runs, and a small real run (one short episode per scenario, in-process)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import targets, traffic_targets

REPO = Path(__file__).resolve().parents[1]
FIGURES = REPO / "docs" / "figures"


def _check(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "avfleet.cli", "check", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=900)


@pytest.mark.parametrize("name", ["targets", "targets_poisson"])
def test_the_committed_table_is_what_the_command_writes_of_its_checks(name):
    committed = json.loads((FIGURES / f"{name}.json").read_text())
    traffic = targets.Traffic(committed["seed"], committed["episodes"], tuple(committed.get("set", [])))  # older checks: no --set
    lines = targets.markdown(committed["checks"], traffic)
    assert "\n".join(lines) + "\n" == (FIGURES / f"{name}.md").read_text()


def test_a_ratio_to_an_idm_of_zero_backlog_holds_only_at_zero():
    result = {"x_idm": {"insertion_backlog": None}, "insertion_backlog": 0.0, "idm": {"insertion_backlog": 0.0,
              "collisions": 0}, "collisions": 0}
    assert all(row["ok"] for row in targets.check(result, [("insertion_backlog", None, 1.0)]))
    result["insertion_backlog"] = 1.0
    assert [row["ok"] for row in targets.check(result, [("insertion_backlog", None, 1.0)])] == [False, True]


@pytest.mark.parametrize("args, says", [
    (["--via", "fleet"], "--via fleet"),
    (["--via", ""], "--via"),
    (["--merge0", "/nonexistent/ckpt"], "cannot use policy /nonexistent/ckpt"),
    (["--set", "no_such_field=1"], "--set"),
    (["--episodes", "0"], "--episodes"),
    (["--seed", "2147483647", "--episodes", "2"], "largest SUMO seed"),
    (["--json", str(REPO)], "is a folder"),
])
def test_bad_input_is_refused_with_one_line(args, says):
    proc = _check(*args)
    assert proc.returncode == 2, proc.stderr
    assert says in proc.stderr and "Traceback" not in proc.stderr


def test_help():
    proc = subprocess.run([sys.executable, "-m", "avfleet.cli", "check", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "--via" in proc.stdout and "--out PREFIX" in proc.stdout


@pytest.mark.slow
def test_a_short_check_in_process_writes_its_table_and_exits_by_the_targets(tmp_path):
    proc = _check("--via", "eval", "--episodes", "1", "--horizon", "60", "--out", str(tmp_path / "t"),
                  "--json", str(tmp_path / "all.json"))
    assert proc.returncode in (0, 1), proc.stderr
    result = json.loads((tmp_path / "t.json").read_text())
    assert result == json.loads((tmp_path / "all.json").read_text())
    assert [(c["trained_on"], c["scenario"], c["via"]) for c in result["checks"]] == [
        ("merge2", "merge2", "eval"), ("merge2", "merge0", "eval"), ("merge2", "merge1", "eval"),
        ("merge0", "merge0", "eval"), ("merge0", "merge1", "eval"), ("merge0", "merge2", "eval")]
    assert result["checks"][0]["policy"] == "checkpoints/demand/merge2_attention_s0/policy"  # no machine path
    rows = [row for c in result["checks"] for row in c["rows"]]
    assert len(rows) == 5 + 3 + 3 + 4 + 3 + 3
    assert proc.returncode == (1 if any(not row["ok"] for row in rows) else 0)
    table = (tmp_path / "t.md").read_text()
    assert table in proc.stdout + "\n" and "60 control steps per episode" in table
    assert f"{sum(not row['ok'] for row in rows)} of {len(rows)} targets missed." in table


# -- --traffic random (experiments/traffic_targets.py) ---------------------------------------------

def _result(outflow, speed, idm_outflow=1600.0, idm_speed=5.0, collisions=0):
    return {"outflow_veh_per_hour": outflow, "system_mean_speed": speed, "collisions": collisions,
            "idm": {"outflow_veh_per_hour": idm_outflow, "system_mean_speed": idm_speed},
            "x_idm": {"outflow_veh_per_hour": outflow / idm_outflow, "system_mean_speed": speed / idm_speed}}


def _ok(rows):
    return {row["measure"]: row["ok"] for row in rows}


@pytest.mark.parametrize("name", ["traffic_targets", "traffic_targets_periodic_default"])
def test_the_committed_random_traffic_table_is_what_the_command_writes_of_its_checks(name):
    committed = json.loads((FIGURES / f"{name}.json").read_text())
    assert "\n".join(traffic_targets.markdown(committed)) + "\n" == (FIGURES / f"{name}.md").read_text()
    assert traffic_targets.missed(committed) == sum(not r["ok"] for c in committed["checks"] for r in c["rows"]) > 0


def _measured(upper=None, bounded=None):
    """A share's AV-control rows of the headroom."""
    from experiments import headroom

    return {k: v for k, v in ((headroom.UPPER_BOUND, upper), (headroom.BOUNDED_IDM, bounded)) if v is not None}


def test_the_random_traffic_rows_by_hand():
    upper = _measured({"outflow_veh_per_hour": 1800.0, "system_mean_speed": 9.0})  # gains: 200 veh/h, 4 m/s
    # at a share other than merge2's: >= 1.00x IDM, and half the upper bound's gain: 100 veh/h, 2 m/s
    rows = traffic_targets.share_rows(_result(1700.0, 7.0), 0.2, upper)
    assert _ok(rows) == {"outflow_veh_per_hour": True, "system_mean_speed": True, "outflow_veh_per_hour gain": True,
                         "system_mean_speed gain": True, "collisions": True}
    gain = {r["measure"]: r for r in rows}["system_mean_speed gain"]
    assert (gain["value"], gain["against"], gain["ratio"]) == (2.0, 4.0, 0.5)
    assert _ok(traffic_targets.share_rows(_result(1699.0, 6.9), 0.2, upper)) == {
        "outflow_veh_per_hour": True, "system_mean_speed": True, "outflow_veh_per_hour gain": False,
        "system_mean_speed gain": False, "collisions": True}
    # merge2's own share adds 1.05x and 1.20x: 1700/1600 = 1.0625 passes, 7/5 = 1.4 passes; 1.04x fails
    own = _ok(traffic_targets.share_rows(_result(1664.0, 7.0), 0.333, upper))
    assert own["outflow_veh_per_hour"] is False and own["system_mean_speed"] is True
    # under IDM fails at any share; a collision fails; no upper bound measured: its gain cannot be shown
    assert _ok(traffic_targets.share_rows(_result(1599.0, 5.0), 0.1, upper))["outflow_veh_per_hour"] is False
    assert _ok(traffic_targets.share_rows(_result(1700.0, 7.0, collisions=1), 0.1, upper))["collisions"] is False
    blind = traffic_targets.share_rows(_result(1900.0, 10.0), 0.4, None)
    assert [r["ok"] for r in blind if r["measure"].endswith("gain")] == [False, False]
    assert all(r["against"] is None for r in blind if r["measure"].endswith("gain"))
    # Flow's periodic merge2: no lower than the reference on each measure
    ref = _result(1788.0, 7.8)
    assert _ok(traffic_targets.periodic_rows(_result(1788.0, 7.8), ref)) == {
        "outflow_veh_per_hour": True, "system_mean_speed": True, "collisions": True}
    assert not _ok(traffic_targets.periodic_rows(_result(1790.0, 7.7), ref))["system_mean_speed"]


def test_a_target_the_upper_bound_misses_too_is_marked_above_the_headroom():
    # the upper bound at merge2's share: 1.02x IDM's outflow (1632/1600), 0.96x its system speed (4.8/5)
    upper = _measured({"outflow_veh_per_hour": 1632.0, "system_mean_speed": 4.8})
    rows = {r["measure"]: r for r in traffic_targets.share_rows(_result(1620.0, 4.9), 0.333, upper)}
    # 1.05x outflow and 1.20x speed are above it; its outflow clears 1.00x, its speed does not
    assert rows["outflow_veh_per_hour"]["above_headroom"] == pytest.approx(1.02)
    assert rows["system_mean_speed"]["above_headroom"] == pytest.approx(0.96)
    # aimed at the headroom instead: 1620/1600 = 1.01x under 1.02x, 4.9/5 = 0.98x over 0.96x
    assert (rows["outflow_veh_per_hour"]["at_headroom"], rows["system_mean_speed"]["at_headroom"]) == (False, True)
    # a positive gain keeps its ratio (20 of 32 veh/h); the upper bound's speed gain of -0.2 m/s is no gain to
    # take half of: the target is IDM's level, which -0.1 m/s misses, aimed at the -0.2 that AV control reached
    assert (rows["outflow_veh_per_hour gain"]["ratio"], rows["outflow_veh_per_hour gain"]["above_headroom"]) == (
        0.625, None)
    speed_gain = rows["system_mean_speed gain"]
    assert speed_gain["ratio"] is None and speed_gain["above_headroom"] == pytest.approx(-0.2)
    assert (speed_gain["ok"], speed_gain["at_headroom"]) == (False, True)
    assert rows["system_mean_speed"]["ok"] is False
    # within the headroom, nothing is marked, and at another share only the 1.00x bounds count
    assert all(r["above_headroom"] is None and r["at_headroom"] is None
               for r in traffic_targets.share_rows(_result(1620.0, 4.9), 0.2, _measured(
                   {"outflow_veh_per_hour": 1700.0, "system_mean_speed": 6.0})))
    result = {"seed": 5000, "episodes": 1, "reference_hash": "r",
              "checks": [{"traffic": "poisson", "av_share": 0.333, "via": "eval", "policy_hash": "p",
                          "rows": list(rows.values())}]}
    table = "\n".join(traffic_targets.markdown(result))
    assert ("FAIL (above the headroom: the upper bound is at 0.960x); at the headroom: PASS" in table
            and "FAIL (above the headroom: the upper bound is at 1.020x); at the headroom: FAIL" in table)
    assert "FAIL (above the headroom: the upper bound gains -0.20); at the headroom: PASS" in table
    assert traffic_targets.missed(result) == 3 and traffic_targets.above_headroom(result) == 3
    assert traffic_targets.aimed(result) == (2, 3)
    assert table.endswith("3 of 5 targets missed, 3 of them above the measured headroom (no AV control measured "
                          "meets them); aimed at the headroom instead, 2 of 3 met.")
    # a policy under IDM no longer passes half of a loss, however near IDM (-0.01 m/s against -0.2)
    near = {r["measure"]: r for r in traffic_targets.share_rows(_result(1620.0, 4.99), 0.333, upper)}
    assert near["system_mean_speed gain"]["ok"] is False and near["system_mean_speed gain"]["at_headroom"] is True


def test_the_headroom_is_the_best_av_control_measured():
    # the bounded IDM above the upper bound on speed (0.99x against 0.96x), under it on outflow
    measured = _measured({"outflow_veh_per_hour": 1632.0, "system_mean_speed": 4.8},
                         {"outflow_veh_per_hour": 1584.0, "system_mean_speed": 4.95})
    rows = {r["measure"]: r for r in traffic_targets.share_rows(_result(1616.0, 4.93), 0.2, measured)}
    speed, outflow = rows["system_mean_speed"], rows["outflow_veh_per_hour"]
    assert (speed["headroom_by"], speed["above_headroom"]) == (traffic_targets.headroom.BOUNDED_IDM,
                                                              pytest.approx(0.99))
    assert speed["ok"] is False and speed["at_headroom"] is True  # 0.986 shows as 0.99x: at the headroom
    assert "the bounded IDM is at 0.990x); at the headroom: PASS" in traffic_targets._verdict(speed)
    assert outflow["ok"] is True and outflow["above_headroom"] is None  # 1.01x: 1.00x is within the headroom
    # the gain still counts against the upper bound alone (+32 veh/h: 16 needed, 16 reached)
    assert rows["outflow_veh_per_hour gain"]["ok"] is True
    # the upper bound loses speed (-0.2 m/s), the bounded IDM less (-0.05): the gain's aim is the bounded IDM's
    speed_gain = rows["system_mean_speed gain"]
    assert (speed_gain["ok"], speed_gain["headroom_by"]) == (False, traffic_targets.headroom.BOUNDED_IDM)
    assert speed_gain["above_headroom"] == pytest.approx(-0.05)
    assert speed_gain["at_headroom"] is True  # -0.07 m/s against -0.05: 0.99x IDM's, as the bounded IDM's
    # with only the bounded IDM measured, no gain can be shown
    alone = {r["measure"]: r for r in traffic_targets.share_rows(
        _result(1616.0, 4.93), 0.2, _measured(bounded={"outflow_veh_per_hour": 1584.0, "system_mean_speed": 4.95}))}
    assert alone["system_mean_speed gain"]["against"] is None and not alone["system_mean_speed gain"]["ok"]
    assert alone["system_mean_speed"]["headroom_by"] == traffic_targets.headroom.BOUNDED_IDM


def test_the_headroom_is_read_only_from_a_headroom_of_the_same_seeds():
    from experiments import headroom

    held = traffic_targets.Held(5000, 2)
    row, bounded = {"outflow_veh_per_hour": 1800.0, "system_mean_speed": 9.0}, {"outflow_veh_per_hour": 1700.0}
    res = {"seeds": [5000, 5001], "results": {
        "0.1": {"IDM": {}, headroom.UPPER_BOUND: row, headroom.BOUNDED_IDM: bounded},
        "0.2": {"IDM": {}, "IDM + ALINEA": row}, "0.4": {"IDM": {}, headroom.BOUNDED_IDM: bounded}}}
    # the meter is no AV control: a share with none of it has no headroom rows
    assert traffic_targets.headroom_rows(res, held) == {
        0.1: {headroom.UPPER_BOUND: row, headroom.BOUNDED_IDM: bounded}, 0.4: {headroom.BOUNDED_IDM: bounded}}
    assert traffic_targets.headroom_rows(None, held) == {}
    for other in (traffic_targets.Held(5000, 3), traffic_targets.Held(5000, 2, horizon=60)):
        with pytest.raises(targets.CheckError, match="the headroom was measured on seeds"):
            traffic_targets.headroom_rows(res, other)


@pytest.mark.parametrize("args, says", [
    (["--set", "av_share=0.2"], "--set: --traffic random sets the arrivals"),
    (["--merge0", "checkpoints/demand/merge0_attention_s0/policy"], "--merge0: --traffic random checks"),
    (["--via", "fleet"], "--via fleet"),
    (["--reference", "/nonexistent/ckpt"], "cannot use policy /nonexistent/ckpt"),
    (["--headroom", str(REPO / "README.md")], "--headroom"),
    (["--episodes", "3"], "the headroom was measured on seeds"),
])
def test_bad_random_traffic_input_is_refused_with_one_line(args, says):
    proc = _check("--traffic", "random", *args)
    assert proc.returncode == 2, proc.stderr
    assert says in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.slow
def test_a_short_random_traffic_check_writes_its_table_and_exits_by_the_targets(tmp_path):
    proc = _check("--traffic", "random", "--via", "eval", "--episodes", "1", "--horizon", "60",
                  "--headroom", str(tmp_path / "none.json"), "--out", str(tmp_path / "t"),
                  "--reference", "checkpoints/merge2_attention")
    assert proc.returncode == 1, proc.stderr  # no upper bound measured: its gains cannot be shown
    result = json.loads((tmp_path / "t.json").read_text())
    assert [(c["traffic"], c["av_share"], c["via"]) for c in result["checks"]] == [
        ("poisson", 0.1, "eval"), ("poisson", 0.2, "eval"), ("poisson", 0.333, "eval"), ("poisson", 0.4, "eval"),
        ("periodic", None, "eval")]
    assert result["headroom"] is None and result["upper_bound_shares"] == []
    # the bundled default is checked by default; here it is its own reference
    assert result["reference_hash"] == result["checks"][-1]["policy_hash"] == "da7ce6c9a9974515"
    rows = result["checks"][-1]["rows"]
    assert [r["ratio"] for r in rows[:2]] == [1.0, 1.0] and all(r["ok"] for r in rows)  # itself, on the same seeds
    n = sum(len(c["rows"]) for c in result["checks"])
    assert n == 4 * 5 + 3  # per share 2 bounds (at merge2's own share the higher ones), 2 gains, collisions
    table = (tmp_path / "t.md").read_text()
    assert table in proc.stdout + "\n" and f"{traffic_targets.missed(result)} of {n} targets missed" in table


@pytest.mark.slow
@pytest.mark.ros
def test_the_random_traffic_check_through_the_fleet_gives_the_inprocess_figures(tmp_path, ros_env):
    proc = _check("--traffic", "random", "--via", "eval,run", "--episodes", "1", "--horizon", "30",
                  "--headroom", str(tmp_path / "none.json"), "--json", str(tmp_path / "r.json"))
    assert proc.returncode == 1, proc.stderr  # os.environ is ros_env's: its domain and log folder
    by = {}
    for c in json.loads((tmp_path / "r.json").read_text())["checks"]:
        by.setdefault((c["traffic"], c["av_share"]), {})[c["via"]] = [(r["measure"], r["value"]) for r in c["rows"]]
    assert len(by) == 5 and all(set(v) == {"eval", "run"} for v in by.values())
    for where, v in by.items():
        assert v["eval"] == v["run"], where  # lockstep, no loss: the fleet decides as the in-process fleet
