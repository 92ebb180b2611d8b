"""The scenario seen from outside: the CLI, SUMO's own outputs, plain `sumo`, the time-space plot.

Everything here runs `avfleet` (or `sumo`) as a child process, so each command gets its own
libsumo simulation, as a user's shell would.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET

import pytest

from merge_scenario import get_scenario, outputs
from merge_scenario.export import run_plain_sumo


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    e = dict(os.environ)
    e["AVFLEET_CACHE_DIR"] = str(tmp_path_factory.getbasetemp() / "avfleet-cache")
    return e


def avfleet(env, *args, check=True):
    # Not `-m avfleet.cli`: as __main__ the module would define a second CommandError class.
    cmd = [sys.executable, "-c", "import sys; from avfleet.cli import main; sys.exit(main())", *args]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    if check and proc.returncode != 0:
        raise AssertionError(f"avfleet {' '.join(args)} -> {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


def test_baseline_merge0_three_episodes(env, tmp_path):
    out = tmp_path / "b.json"
    proc = avfleet(env, "baseline", "--scenario", "merge0", "--episodes", "3", "--json", str(out),
                   "--no-progress")
    res = json.loads(out.read_text())
    assert res["scenario"] == "merge0" and res["controller"] == "idm"
    assert [e["seed"] for e in res["episodes"]] == [0, 1, 2]
    for e in res["episodes"]:
        assert {"seed", "mean_speed", "outflow_veh_per_hour", "return", "collisions", "max_avs"} <= set(e)
        assert e["collisions"] == 0
    for key in ("mean_speed", "outflow_veh_per_hour", "return"):
        assert res[key] == pytest.approx(sum(e[key] for e in res["episodes"]) / 3)
    # The baseline's acceptance band: mean speed within 7.5-9.5 m/s and no collisions.
    assert 7.5 <= res["mean_speed"] <= 9.5
    assert res["collisions"] == 0
    assert "mean ± 95% CI" in proc.stdout and "merge0" in proc.stdout


def test_summary_output_agrees_with_reported_mean_speed_and_plot(env, tmp_path):
    out = tmp_path / "run"
    avfleet(env, "baseline", "--scenario", "merge1", "--episodes", "2", "--seed", "7",
            "--sumo-output", str(out), "--json", str(tmp_path / "b.json"), "--no-progress")
    res = json.loads((tmp_path / "b.json").read_text())
    cfg = get_scenario("merge1")
    for i, ep in enumerate(res["episodes"]):
        d = out / f"episode_{i:03d}_seed_{ep['seed']}"
        for name in (outputs.SUMMARY_FILE, outputs.TRIPINFO_FILE, outputs.FCD_FILE, outputs.SCENARIO_FILE):
            assert (d / name).exists(), name
        rows = outputs.read_summary(d / outputs.SUMMARY_FILE)
        # SUMO's own summary, sampled at the control-step instants, weighted by running vehicles.
        sumo_mean = outputs.summary_mean_speed(rows, cfg.sim_step, every=cfg.control_dt,
                                               until=cfg.episode_seconds)
        assert sumo_mean == pytest.approx(ep["mean_speed"], abs=2e-4)  # summary has 4 decimals
        # ...and over every SUMO step it is still close.
        assert outputs.summary_mean_speed(rows, cfg.sim_step) == pytest.approx(ep["mean_speed"], abs=0.05)
        last = [r for r in rows if r.time + cfg.sim_step <= cfg.episode_seconds + 1e-9][-1]
        assert last.arrived == ep["arrivals"]
        trips = ET.parse(d / outputs.TRIPINFO_FILE).getroot().findall("tripinfo")
        assert len(trips) >= ep["arrivals"]
    png = tmp_path / "ts.png"
    avfleet(env, "plot", "timespace", "--run", str(out), "--episode", "1", "--out", str(png))
    assert png.stat().st_size > 20_000 and png.read_bytes()[:4] == b"\x89PNG"
    png2 = tmp_path / "ts2.png"
    avfleet(env, "plot", "timespace", "--fcd", str(out / "episode_000_seed_7" / "fcd.xml"), "--out", str(png2))
    assert png2.exists()
    # Two runs side by side, and their queues overlaid.
    png3 = tmp_path / "ts3.png"
    avfleet(env, "plot", "timespace", "--run", str(out), "--run", str(out / "episode_001_seed_8"),
            "--label", "seed 7", "--label", "seed 8", "--out", str(png3))
    assert png3.stat().st_size > png.stat().st_size
    q = tmp_path / "queue.png"
    avfleet(env, "plot", "queue", "--run", str(out), "--summary", str(out / "episode_001_seed_8" / "summary.xml"),
            "--out", str(q))
    assert q.read_bytes()[:4] == b"\x89PNG"
    p = avfleet(env, "plot", "queue", "--run", str(out), "--label", "a", "--label", "b", "--out", str(q),
                check=False)
    assert p.returncode == 2 and "--label given 2 times for 1 runs" in p.stderr


def test_export_runs_in_plain_sumo(env, tmp_path):
    out = tmp_path / "exp"
    avfleet(env, "scenario", "export", "--scenario", "merge0", "--horizon", "120", "--out", str(out))
    files = {p.name for p in out.iterdir()}
    assert {"merge0.sumocfg", "merge0.net.xml", "merge0.rou.xml", "merge0.add.xml", "README.md"} <= files
    readme = (out / "README.md").read_text()
    assert "speed mode" in readme and "plain `sumo -c merge0.sumocfg`" in readme
    assert "right of way" in readme.lower() and "947.68" in readme
    # Self-contained: every file the config names is beside it, by relative path.
    cfg_root = ET.parse(out / "merge0.sumocfg").getroot()
    for tag in ("net-file", "route-files", "additional-files"):
        assert (out / cfg_root.find(f"input/{tag}").get("value")).exists()
    # The plain `sumo` binary runs it to the configured end, with no errors.
    summary = tmp_path / "summary.xml"
    proc = run_plain_sumo(out / "merge0.sumocfg", summary)
    assert proc.returncode == 0, proc.stderr
    assert "Error" not in proc.stderr
    rows = outputs.read_summary(summary)
    assert rows[-1].time == pytest.approx(119.5) and rows[-1].inserted > 50
    # The measured speed-mode effect in the README: plain SUMO is slower than the benchmark.
    plain, bench = [float(line.split("|")[2]) for line in readme.splitlines()
                    if line.startswith("| plain") or line.startswith("| the benchmark")]
    assert plain < bench


@pytest.mark.parametrize("args, named", [
    (["baseline", "--json", "/proc/x.json"], "--json"),
    (["baseline", "--json", "/tmp"], "--json /tmp: is a folder"),
    (["baseline", "--sumo-output", "/proc/x"], "--sumo-output"),
    (["baseline", "--horizon", "0"], "--horizon: must be in [1, 100000], got 0"),
    (["baseline", "--seed", "-1"], "--seed: must be in [0, 2147483647]"),
    (["run", "--out", "/proc/x"], "--out /proc/x"),
    (["run", "--domain-id", "300"], "--domain-id: must be in [0, 232]"),
    (["run", "--deadline", "0"], "--deadline: must be a finite number > 0"),
    (["run", "--real-time-factor", "-1"], "--real-time-factor"),
    (["run", "--gather-timeout", "-1"], "--gather-timeout"),
    (["run", "--ready-timeout", "-1"], "--ready-timeout"),
    (["run", "--pool", "0"], "--pool: must be in [1, 500], got 0"),
    (["run", "--nodes-per-process", "0"], "--nodes-per-process: must be >= 1, got 0"),
    (["run", "--mode", "threads", "--nodes-per-process", "4"], "--nodes-per-process is for processes mode"),
    (["run", "--namespace", "a b"], "--namespace: not a ROS namespace"),
    (["run", "--key-file", "/nowhere/key"], "key file /nowhere/key: No such file"),
    (["agent", "--slot", "0"], "--key-file is required"),
    (["bridge"], "--key-file is required"),
    (["swap", "--policy", "checkpoints/merge2_attention"], "--key-file is required"),
    (["agent", "--slot", "0", "--key-file", "/nowhere", "--bridge-gone-timeout", "-1"], "--bridge-gone-timeout"),
    (["eval", "--policy", "checkpoints/merge2_attention", "--json", "/proc/x.json"], "--json"),
])
def test_bad_options_are_refused_before_anything_runs(env, args, named):
    """One line naming the option, exit 2, and no traceback, before any simulation or process starts."""
    p = avfleet(env, *args, check=False)
    assert p.returncode == 2, p.stdout + p.stderr
    assert named in p.stderr and "Traceback" not in p.stderr


@pytest.mark.parametrize("var, value, named", [
    ("ROS_DOMAIN_ID", "abc", "ROS_DOMAIN_ID='abc' is not an integer"),
    ("ROS_DOMAIN_ID", "999", "ROS_DOMAIN_ID=999 is outside 0..232"),
    ("RMW_IMPLEMENTATION", "rmw_cyclonedds_cpp", "only rmw_fastrtps_cpp is installed"),
])
def test_bad_ros_settings_are_refused_before_anything_runs(env, tmp_path, var, value, named):
    p = avfleet(env | {var: value}, "run", "--out", str(tmp_path / "run"), check=False)
    assert p.returncode == 2 and named in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "run" / "bridge.log").exists()


def test_a_key_file_others_can_read_is_refused(env, tmp_path):
    key = tmp_path / "k"
    key.write_text("00" * 32 + "\n")
    key.chmod(0o644)
    p = avfleet(env, "run", "--key-file", str(key), "--out", str(tmp_path / "run"), check=False)
    assert p.returncode == 2 and f"chmod 600 {key}" in p.stderr and "Traceback" not in p.stderr


def test_cli_user_errors_name_the_problem(env, tmp_path):
    p = avfleet(env, "baseline", "--scenario", "merge0", "--set", "horizon=0", check=False)
    assert p.returncode == 2 and "horizon" in p.stderr
    p = avfleet(env, "baseline", "--scenario", "merge7", check=False)
    assert p.returncode == 2 and "merge7" in p.stderr
    p = avfleet(env, "baseline", "--episodes", "0", check=False)
    assert p.returncode == 2 and "--episodes" in p.stderr
    p = avfleet(env, "plot", "timespace", "--fcd", str(tmp_path / "nope.xml"), "--out", str(tmp_path / "x.png"),
                check=False)
    assert p.returncode == 2 and "nope.xml" in p.stderr
    p = avfleet(env, "scenario", "show", "--scenario", "merge2", "--set", "pre_merge_length=300",
                "--json", str(tmp_path / "s.json"))
    facts = json.loads((tmp_path / "s.json").read_text())
    assert facts["config"]["pre_merge_length"] == 300 and facts["network"]["merge_priority"] == "ramp"
    assert facts["network"]["lane_length_m"]["left_0"] == 300.0
