"""`avfleet study`: a spec's runs trained, interrupted and resumed, evaluated and tabled, locally and
through a Ray head bound to loopback; figures and tables regenerated from the logs alone, bit for
bit; bad specs refused naming the field."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from conftest import session_members

import experiments.executors
import experiments.folder
import experiments.plan
import experiments.render
import experiments.spec
from fleet_contract import rosenv
from fleet_launch.commandline import CommandError
from training import ppo

ROOT = Path(__file__).resolve().parents[1]
AVFLEET = str(Path(sys.executable).with_name("avfleet"))
RAY = str(Path(sys.executable).with_name("ray"))

# Two tiny runs of one group on merge0 (iterations of 2 episodes of 50 steps), evaluated on merge0.
TINY = """
[study]
title = "tiny"
runs_dir = "{runs}"

[train]
scenario = "merge0"
arch = "attention"
timesteps = {steps}
horizon = 50
episodes_per_iter = 2
workers = 0
compile = false
reward = "flow"
seeds = [0, 1]

[[runs]]
name = "k{{max_rel_pos}}"
label = "C = {{C}}"
max_rel_pos = 1

[eval]
scenarios = ["merge0"]
seed = 1000
episodes = 2
horizon = 40

[[figure]]
name = "curves"
title = "tiny"

[[table]]
name = "table"
title = "tiny"
"""


def write_spec(folder: Path, steps: int, text: str = TINY) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    spec = folder / "tiny.toml"
    spec.write_text(text.format(runs=folder / "runs", steps=steps))
    return spec


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def study_cmd(spec: Path, *args: str) -> list[str]:
    return [AVFLEET, "study", str(spec), "--no-progress", *args]


def tiny_cfg(out: Path, seed: int, steps: int) -> ppo.PPOConfig:
    """The spec's training settings, as `avfleet train` builds them from its options."""
    return ppo.PPOConfig(scenario="merge0", arch="attention", timesteps=steps, seed=seed, out=str(out), workers=0,
                         compile=False, reward="flow", episodes_per_iter=2, max_rel_pos=1, progress=False,
                         env_overrides={"horizon": 50})


# -- locally: interrupted, resumed, evaluated -------------------------------------------------------

def test_local_study_resumes_an_interrupted_run_and_evaluates(tmp_path):
    steps = 600  # 6 iterations
    spec = write_spec(tmp_path, steps)
    runs = tmp_path / "runs"
    reference = ppo.train(tiny_cfg(tmp_path / "ref", 0, steps))["policy_hash"]  # never interrupted
    ppo.train(tiny_cfg(runs / "k1_s0", 0, 300))  # a run interrupted after its third iteration
    proc = subprocess.Popen(study_cmd(spec, "--workers", "2"), cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not (runs / "k1_s1" / "train.log").exists():
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < deadline, "the second training did not start within 120 s"
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)  # the study stops its trainings as a Ctrl-C would
        out, _ = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130 and "interrupted" in out, out
    assert not session_members({proc.pid}), "a training outlived the interrupted study"
    assert experiments.folder.reached(runs / "k1_s1" / "progress.csv") < steps  # stopped, not left to finish
    assert not (tmp_path / "tiny" / "logs" / "k1_s1").exists()  # unfinished runs stay out of the study folder

    res = subprocess.run(study_cmd(spec, "--workers", "2", "--json", str(tmp_path / "summary.json")), cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    by_run = {r["run"]: r for r in summary["runs"]}
    assert by_run["k1_s0"]["state"] in ("resumed", "done") and by_run["k1_s0"]["steps"] == steps
    assert by_run["k1_s1"]["state"] in ("trained", "resumed") and by_run["k1_s1"]["steps"] == steps
    # (IDM's baseline may have finished before the interrupt: then it is not run again)
    assert set(summary["evaluated"]) - {"IDM on merge0"} == {"k1_s0 on merge0", "k1_s1 on merge0"}
    assert not summary["failed"]
    # the resumed run is the uninterrupted one: no iteration lost or repeated, the same final policy
    assert "--resume" in (runs / "k1_s0" / "train.log").read_text()
    for run in ("k1_s0", "k1_s1"):
        assert [int(r["iteration"]) for r in rows(runs / run / "progress.csv")] == list(range(1, 7))
    assert by_run["k1_s0"]["policy_hash"] == reference
    folder = tmp_path / "tiny"
    for run in ("k1_s0", "k1_s1"):
        assert (folder / "logs" / run / "progress.csv").read_bytes() == (runs / run / "progress.csv").read_bytes()
        assert experiments.folder.policy_hash(folder / "logs" / run / "policy") == by_run[run]["policy_hash"]
        ev = json.loads((folder / "evals" / "merge0" / f"{run}.json").read_text())
        assert ev["policy_hash"] == by_run[run]["policy_hash"] and [e["seed"] for e in ev["episodes"]] == [1000, 1001]
        assert ev["config"]["horizon"] == 40 and ev["evaluation"] == "decentralised"
    idm = json.loads((folder / "evals" / "merge0" / "idm.json").read_text())
    assert idm["controller"] == "idm" and [e["seed"] for e in idm["episodes"]] == [1000, 1001]
    table = (folder / "tables" / "table.md").read_text()
    assert "| C = 3 | merge0 | 2 | " in table and "| IDM | merge0 | - | " in table
    assert (folder / "figures" / "curves.png").read_bytes().startswith(b"\x89PNG")
    # nothing left to do: a rerun would only regenerate the figures
    assert experiments.plan.plan(experiments.spec.load_spec(str(spec)), runs) == ([], [], 0)
    # a larger budget extends the same runs (and re-evaluates them)
    bigger = experiments.spec.load_spec(str(write_spec(tmp_path / "bigger", steps + 100)))
    queue, _, total = experiments.plan.plan(dataclasses.replace(bigger, folder=folder, runs_dir=runs), runs)
    assert sorted(t["name"] for t in queue if t["kind"] == "train") == ["k1_s0", "k1_s1"] and total == 4
    assert not any(t["inputs"] for t in queue if t["kind"] == "train")  # the run folders hold their state
    # ... and continues them from the study folder's logs where the run folders are gone (a fresh checkout)
    assert (folder / "logs" / "k1_s0" / "trainer_state.pt").read_bytes() == (runs / "k1_s0" / "trainer_state.pt").read_bytes()
    fresh = tmp_path / "fresh-runs"
    queue, _, _ = experiments.plan.plan(dataclasses.replace(bigger, folder=folder, runs_dir=fresh), fresh)
    task = next(t for t in queue if t["name"] == "k1_s0")
    assert sorted(task["inputs"]) == ["config.json", "progress.csv", "trainer_state.pt"]
    res = experiments.executors.execute(task)
    assert res["state"] == "resumed", res["tail"]
    assert [int(r["iteration"]) for r in rows(fresh / "k1_s0" / "progress.csv")] == list(range(1, 8))
    assert experiments.folder.reached(fresh / "k1_s0" / "progress.csv") == steps + 100
    # the same policy as one run of the larger budget, never stopped
    assert experiments.folder.policy_hash(fresh / "k1_s0" / "policy") == ppo.train(tiny_cfg(tmp_path / "ref7", 0, steps + 100))[
        "policy_hash"]


# -- figures and tables from the logs alone -------------------------------------------------------

HAND = """
[study]
title = "hand"
runs_dir = "{runs}"

[train]
scenario = "merge0"
timesteps = 100
reward = "flow"
seeds = [0, 1, 2]

[[runs]]
name = "k{{max_rel_pos}}"
label = "C = {{C}}"
max_rel_pos = [1, 0]

[eval]
scenarios = ["merge0"]
seed = 1000
episodes = 2

[[figure]]
name = "curves"

[[table]]
name = "table"
training = ["system_mean_speed"]
"""


def hand_logs(folder: Path) -> None:
    """Logs written by hand: group k1 evaluates to outflows 1500/1600/1700, k0 to 1200/1300/1400;
    in training, every run's system speed climbs 1, 2, ..., 10 (k1) or 0.5, 1, ..., 5 (k0)."""
    from training.ppo import PROGRESS_FIELDS

    measures = ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_speed", "return")
    for g, outflows, scale in (("k1", (1500, 1600, 1700), 1.0), ("k0", (1200, 1300, 1400), 0.5)):
        for seed, outflow in enumerate(outflows):
            run = f"{g}_s{seed}"
            d = folder / "logs" / run
            (d / "policy").mkdir(parents=True)
            (d / "policy" / "policy.json").write_text(json.dumps({"content_hash": f"{run:0<16}"}))
            with open(d / "progress.csv", "w", newline="") as f:
                w = csv.DictWriter(f, PROGRESS_FIELDS, restval="0")
                w.writeheader()
                for i in range(1, 11):
                    w.writerow({"iteration": i, "timesteps": 100 * i + seed, "system_mean_speed": scale * i,
                                "episode_return_mean": 10 * i + seed, "outflow_veh_per_hour": 1000 + seed})
            ev = {"episodes": [{"seed": 1000}, {"seed": 1001}], "config": {}, "policy_hash": f"{run:0<16}",
                  **{k: 1.0 for k in measures}, "outflow_veh_per_hour": float(outflow), "collisions": 0}
            (folder / "evals" / "merge0").mkdir(parents=True, exist_ok=True)
            (folder / "evals" / "merge0" / f"{run}.json").write_text(json.dumps(ev))
    idm = {"episodes": [{"seed": 1000}, {"seed": 1001}], "config": {}, "controller": "idm",
           **{k: 2.0 for k in measures}, "outflow_veh_per_hour": 1600.0, "collisions": 0}
    (folder / "evals" / "merge0" / "idm.json").write_text(json.dumps(idm))


def test_tables_and_figures_from_hand_written_logs(tmp_path):
    spec = tmp_path / "hand.toml"
    spec.write_text(HAND.format(runs=tmp_path / "no-runs-here"))
    study = experiments.spec.load_spec(str(spec))
    hand_logs(study.folder)
    made = experiments.render.regenerate(study)
    assert sorted(made["written"]) == [str(study.folder / "figures" / "curves.png"),
                                       str(study.folder / "tables" / "table.md")]
    table = (study.folder / "tables" / "table.md").read_text()
    # mean ± t(0.975, 2) * sd / sqrt(3), sd = 100; ratio to IDM's 1600
    half = 4.302653 * 100 / math.sqrt(3)
    assert f"| C = 3 | merge0 | 3 | 1600 ± {half:.0f} (1.00x) |" in table
    assert f"| C = 1 | merge0 | 3 | 1300 ± {half:.0f} (0.81x) |" in table
    # Welch by hand: difference 300, se = sqrt(100²/3 + 100²/3), df = 4 (equal variances and sizes);
    # Mann-Whitney: 3 against 3 fully separated, exact p = 2 / C(6, 3) = 0.100
    from scipy import stats

    t = 300 / math.sqrt(2 * 100 ** 2 / 3)
    p = 2 * stats.t.sf(t, 4)
    assert f"| C = 3 | C = 1 | held out on merge0 | outflow (veh/h) | 3 vs 3 | {t:.2f} | {p:.3f} | 0.100 |" in table
    # training: the whole run's mean of 1..10 is 5.5, the last tenth is the last iteration's 10; no spread
    assert "| C = 3 | 3 | 1,000-1,002 | 5.50 ± 0.00 (sd 0.00) | 10.00 ± 0.00 (sd 0.00) |" in table
    assert "| C = 1 | 3 | 1,000-1,002 | 2.75 ± 0.00 (sd 0.00) | 5.00 ± 0.00 (sd 0.00) |" in table
    assert "| C = 3 | C = 1 | held out on merge0 | system speed (m/s) | 3 vs 3 | 0.00 | 1.000 | 1.000 |" in table

    png = (study.folder / "figures" / "curves.png").read_bytes()
    assert png.startswith(b"\x89PNG") and b"Software" not in png and b"Matplotlib" not in png
    assert experiments.render.regenerate(study)["unchanged"] == made["written"]  # the same logs give the same bytes
    # --figures-only in another process: the same bytes again, and no run folder needed or made
    for p in made["written"]:
        Path(p).unlink()
    res = subprocess.run(study_cmd(spec, "--figures-only"), cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert (study.folder / "figures" / "curves.png").read_bytes() == png
    assert (study.folder / "tables" / "table.md").read_text() == table
    assert not (tmp_path / "no-runs-here").exists()
    # a group with no finished run is shown as such; an evaluation of an older policy does not count
    shutil.rmtree(study.folder / "logs" / "k0_s2")
    (study.folder / "logs" / "k1_s2" / "policy" / "policy.json").write_text(json.dumps({"content_hash": "f" * 16}))
    experiments.render.regenerate(study)
    table = (study.folder / "tables" / "table.md").read_text()
    assert "| C = 3 | merge0 | 2 | 1550 ± " in table and "| C = 1 | merge0 | 2 | 1250 ± " in table
    # a larger budget: a run logged under it is not finished and counts nowhere (k1_s0 reached 1,000)
    spec.write_text(HAND.format(runs=tmp_path / "no-runs-here").replace("timesteps = 100", "timesteps = 1001"))
    experiments.render.regenerate(experiments.spec.load_spec(str(spec)))
    table = (study.folder / "tables" / "table.md").read_text()
    assert "| C = 3 | merge0 | 1 | 1600 (1.00x) |" in table and "| C = 3 | 2 | 1,001-1,002 | " in table


# A variant of merge0 evaluated beside it: merge0 with Poisson arrivals.
VARIANT = ("scenarios = [\"merge0\"]",
           'scenarios = ["merge0", "merge0-poisson"]\nvariants.merge0-poisson = '
           '{ scenario = "merge0", set = { inflow_process = "poisson" } }')


def test_a_variant_is_evaluated_with_its_fields_set(tmp_path):
    spec = tmp_path / "variant.toml"
    spec.write_text(TINY.format(runs=tmp_path / "runs", steps=600).replace(*VARIANT))
    study = experiments.spec.load_spec(str(spec))
    assert study.evaluation.variants == {"merge0-poisson": ("merge0", {"inflow_process": "poisson"})}
    queue, _, _ = experiments.plan.plan(study, tmp_path / "runs")
    idm = {t["name"]: t for t in queue if t["kind"] == "idm"}
    assert idm["IDM on merge0"]["argv"][:3] == ["baseline", "--scenario", "merge0"]
    assert "--set" not in idm["IDM on merge0"]["argv"]
    variant = idm["IDM on merge0-poisson"]
    assert variant["argv"][:3] == ["baseline", "--scenario", "merge0"]
    assert variant["argv"][-5:-3] == ["--set", 'inflow_process="poisson"']
    assert list(variant["outputs"]) == ["evals/merge0-poisson/idm.json"]
    # the real baseline under the variant; its JSON counts for the variant, the periodic one does not
    res = experiments.executors.execute(variant)
    assert res["state"] == "done", res.get("tail")
    experiments.folder.write_files(study.folder, res["files"])
    made = json.loads((study.folder / "evals" / "merge0-poisson" / "idm.json").read_text())
    assert made["config"]["name"] == "merge0" and made["config"]["inflow_process"] == "poisson"
    path = study.folder / "evals" / "merge0-poisson" / "idm.json"
    assert experiments.folder.eval_current(study, path, None, scenario="merge0-poisson")
    path.write_text(json.dumps({**made, "config": {**made["config"], "inflow_process": "periodic"}}))
    assert not experiments.folder.eval_current(study, path, None, scenario="merge0-poisson")
    assert experiments.folder.eval_current(study, path, None, scenario="merge0")  # a named scenario sets no field
    # its tables say what the variant is
    hand = tmp_path / "hand.toml"
    hand.write_text(HAND.format(runs=tmp_path / "no-runs").replace(*VARIANT))
    hs = experiments.spec.load_spec(str(hand))
    hand_logs(hs.folder)
    experiments.render.regenerate(hs)
    table = (hs.folder / "tables" / "table.md").read_text()
    assert '`merge0-poisson` is merge0 with inflow_process = "poisson".' in table
    assert "| C = 3 | merge0 | 3 | 1600 ± " in table and "| C = 3 | merge0-poisson | 0 |" in table


@pytest.mark.parametrize("edit, message", [
    (("variants.merge0-poisson", "variants.merge2"), "eval.variants.merge2: 'merge2' is a named scenario"),
    (("variants.merge0-poisson", "variants.other"), "eval.variants.other: not evaluated"),
    (('inflow_process = "poisson"', 'inflow_process = "bursty"'), "eval.variants.merge0-poisson: inflow_process"),
    (('inflow_process = "poisson"', "lanes = 3"), "eval.variants.merge0-poisson: "),
    (('inflow_process = "poisson"', "horizon = 10"), "eval.variants.merge0-poisson.set.horizon: the held-out"),
    (('set = { inflow_process = "poisson" }', "set = {}"), "eval.variants.merge0-poisson.set: give the fields"),
    (('scenario = "merge0", set', 'scenario = "merge9", set'), "eval.variants.merge0-poisson: "),
    (('scenario = "merge0", set', 'sceanrio = "merge0", set'), "eval.variants.merge0-poisson.sceanrio: unknown key"),
])
def test_bad_variant_names_the_field(tmp_path, edit, message):
    assert_refused(tmp_path, TINY.format(runs="runs", steps=600).replace(*VARIANT), edit, message)


@pytest.mark.parametrize("spec", sorted((ROOT / "studies").glob("*.toml")), ids=lambda p: p.name)
def test_committed_figures_and_tables_regenerate_bit_for_bit(spec, tmp_path):
    """Every committed figure and table of a study, from its committed logs alone."""
    study = experiments.spec.load_spec(str(spec))
    made = [p for p in sorted(study.folder.glob("figures/*.png")) + sorted(study.folder.glob("tables/*.md"))]
    if not made:
        pytest.skip(f"{study.folder} holds no figure or table yet")
    copy = tmp_path / spec.name
    shutil.copy(spec, copy)
    shutil.copytree(study.folder, tmp_path / study.folder.name, ignore=shutil.ignore_patterns("figures", "tables"))
    out = experiments.render.regenerate(experiments.spec.load_spec(str(copy)))
    assert not out["unchanged"]
    again = sorted((tmp_path / study.folder.name).glob("figures/*.png")) + \
        sorted((tmp_path / study.folder.name).glob("tables/*.md"))
    assert [p.name for p in again] == [p.name for p in made]
    for a, b in zip(made, again):
        assert a.read_bytes() == b.read_bytes(), f"{a} does not regenerate from its logs"


# -- the loss sweep (figure 1c) ---------------------------------------------------------------------

SWEEP = """
[sweep]
scenario = "merge0"
rates = [0, 0.5]
seed = 100
episodes = 2
horizon = 40
via = "inprocess"

[[loss_figure]]
name = "loss"
title = "tiny loss"
"""


def test_a_loss_sweep_follows_each_training_and_makes_its_figure(tmp_path):
    spec = write_spec(tmp_path, 200, TINY + SWEEP)
    res = subprocess.run(study_cmd(spec, "--json", str(tmp_path / "summary.json")), cwd=tmp_path,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert {"k1_s0 loss sweep", "k1_s1 loss sweep", "IDM on merge0, the sweep's seeds"} <= set(summary["evaluated"])
    folder = tmp_path / "tiny"
    study = experiments.spec.load_spec(str(spec))
    sweeps = {}
    for r in summary["runs"]:
        sweeps[r["run"]] = json.loads((folder / "sweeps" / f"{r['run']}.json").read_text())
        assert sweeps[r["run"]]["policy_hash"] == r["policy_hash"] and study.sweep.made(sweeps[r["run"]])
        assert [x["rate"] for x in sweeps[r["run"]]["rates"]] == [0.0, 0.5]
    idm = json.loads((folder / "sweeps" / "idm.json").read_text())
    assert [e["seed"] for e in idm["episodes"]] == [100, 101] and idm["config"]["horizon"] == 40
    table = (folder / "tables" / "loss.md").read_text()
    # the line is the two seeds' mean at each rate
    want = (sweeps["k1_s0"]["rates"][1]["system_mean_speed"] + sweeps["k1_s1"]["rates"][1]["system_mean_speed"]) / 2
    assert "| C = 3 | 2 | 0.5 | " in table and f" | {want:.2f} ± " in table
    assert "| IDM | | any | " in table and "sweep-loss --scenario merge0 --rates 0.0,0.5 --seed 100" in table
    png = (folder / "figures" / "loss.png").read_bytes()
    assert png.startswith(b"\x89PNG")
    assert experiments.plan.plan(study, tmp_path / "runs") == ([], [], 0)  # every sweep is current: nothing to do
    # a sweep of other settings, or of another policy, is not counted and is run again
    other = experiments.spec.load_spec(str(write_spec(tmp_path / "other", 200, TINY + SWEEP.replace("rates = [0, 0.5]",
                                                                                    "rates = [0, 0.8]"))))
    other = dataclasses.replace(other, folder=folder)
    queue, _, total = experiments.plan.plan(other, tmp_path / "runs")
    assert sorted(t["name"] for t in queue) == ["k1_s0 loss sweep", "k1_s1 loss sweep"] and total == 2
    assert experiments.render.render_loss_figure(other, other.loss_figures[0]) is None
    (folder / "logs" / "k1_s1" / "policy" / "policy.json").write_text(json.dumps({"content_hash": "f" * 16}))
    experiments.render.regenerate(study)
    assert "| C = 3 | 1 | 0.5 | " in (folder / "tables" / "loss.md").read_text()


def test_the_sweep_task_gives_each_fleet_its_own_namespace(tmp_path):
    spec = write_spec(tmp_path, 200, TINY + SWEEP.replace('via = "inprocess"', 'via = "ros"'))
    study = experiments.spec.load_spec(str(spec))
    (study.folder / "logs" / "k1.5_s0" / "policy").mkdir(parents=True)
    task = experiments.plan.sweep_task(study, "k1.5_s0")
    ns = task["argv"][task["argv"].index("--namespace") + 1]
    assert ns == "study_k1_5_s0" and task["cpus"] == 2 and task["alone"]
    from fleet_launch.fleet_options import ros_namespace
    assert ros_namespace(ns) == "/study_k1_5_s0"


def test_locally_a_ros_sweep_runs_alone():
    import concurrent.futures

    train, ros_sweep = {"name": "t", "kind": "train"}, {"name": "s", "kind": "sweep", "alone": True}
    ex = experiments.executors.LocalExecutor(2)
    try:
        assert ex.has_room(train) and ex.has_room(ros_sweep)
        ex.running[concurrent.futures.Future()] = train
        assert ex.has_room(train) and not ex.has_room(ros_sweep)  # waits for the training to end
        ex.running.clear()
        ex.running[concurrent.futures.Future()] = ros_sweep
        assert not ex.has_room(train) and not ex.has_room(ros_sweep)  # nothing joins it
        ex.running.clear()
        ex.running.update({concurrent.futures.Future(): train, concurrent.futures.Future(): train})
        assert not ex.has_room(train)  # --workers 2
    finally:
        ex.running.clear()
        ex.close()


# -- bad specs --------------------------------------------------------------------------------------

def assert_refused(tmp_path: Path, text: str, edit: tuple[str, str], message: str) -> None:
    """The spec ``text`` with ``edit`` made is refused, the error starting with ``message``."""
    assert edit[0] in text
    spec = tmp_path / "bad.toml"
    spec.write_text(text.replace(*edit, 1))
    with pytest.raises(CommandError) as e:
        experiments.spec.load_spec(str(spec))
    assert str(e.value).startswith(f"{spec}: {message}"), str(e.value)


@pytest.mark.parametrize("edit, message", [
    (("max_rel_pos = 1", "max_rel_pos = -1"), "runs[0].max_rel_pos: must be >= 0, got -1"),
    (("max_rel_pos = 1", "max_rel_pos = 1\nlr = 'fast'"), "runs[0].lr: must be a number, got 'fast'"),
    (("timesteps = 600", "timesteps = 6e2"), "train.timesteps: must be an integer, got 600.0"),
    (("timesteps = 600\n", ""), "runs[0].timesteps: missing"),
    (("seeds = [0, 1]", "seeds = [0, 0]"), "train.seeds: must be a list of distinct training seeds"),
    (("max_rel_pos = 1", "max_rel_pos = 1\nout = 'x'"), "runs[0].out: unknown key"),
    (("scenario = \"merge0\"", "scenario = \"merge9\""), "train.scenario: "),
    (("scenario = \"merge0\"", "scenario = \"toy\""), "train.scenario: a study evaluates on SUMO scenarios"),
    (("name = \"k{max_rel_pos}\"", "name = \"k\""), "runs[0].name: 'k' names two groups"),
    (("name = \"k{max_rel_pos}\"", "name = \"k_s1\""), "runs[0].name: 'k_s1' would read as a run"),
    (("name = \"k{max_rel_pos}\"", "name = \"k{nope}\""), "runs[0].name: cannot fill it in"),
    (("episodes = 2", "episodes = 0"), "eval.episodes: must be an integer >= 1, got 0"),
    (("seed = 1000", "seed = 100000000"), "eval.seed: must be an integer in [0, 99999998]"),
    (("scenarios = [\"merge0\"]", "scenarios = [\"merge7\"]"), "eval.scenarios: "),
    (("title = \"tiny\"\n\n[[table]]", "title = \"tiny\"\ngroups = [\"k3\"]\n\n[[table]]"),
     "figure[0].groups: unknown 'k3' (known: k1)"),
    (("[[table]]\nname = \"table\"", "[[table]]\nname = \"t b\""), "table[0].name: must be a name"),
    (("[eval]", "[evaluation]"), "evaluation: unknown key"),
])
def test_bad_spec_names_the_field(tmp_path, edit, message):
    text = TINY.format(runs="runs", steps=600)
    if "names two groups" in message:
        text = text.replace("max_rel_pos = 1", "max_rel_pos = [1, 0]")
    assert_refused(tmp_path, text, edit, message)


@pytest.mark.parametrize("edit, message", [
    (("rates = [0, 0.5]", "rates = [0, 1.5]"), "sweep.rates: must be a list of distinct loss rates in [0, 1]"),
    (("rates = [0, 0.5]", "rates = [0, 0]"), "sweep.rates: must be a list of distinct"),
    (('via = "inprocess"', 'via = "carrier pigeon"'), "sweep.via: must be one of ros, inprocess"),
    (('scenario = "merge0"\nrates', 'scenario = "merge9"\nrates'), "sweep.scenario: "),
    (("episodes = 2\nhorizon = 40\nvia", "episodes = 0\nhorizon = 40\nvia"), "sweep.episodes: must be an integer >= 1"),
    (('name = "loss"', 'name = "table"'), "loss_figure[0].name: a second figure or table named 'table'"),
    (("[sweep]", "[sweeps]"), "sweeps: unknown key"),
])
def test_bad_sweep_spec_names_the_field(tmp_path, edit, message):
    assert_refused(tmp_path, TINY.format(runs="runs", steps=600) + SWEEP, edit, message)


def test_a_loss_figure_needs_the_sweep(tmp_path):
    spec = tmp_path / "bad.toml"
    spec.write_text(TINY.format(runs="runs", steps=600) + '\n[[loss_figure]]\nname = "loss"\n')
    with pytest.raises(CommandError, match="loss_figure\\[0\\]: a loss figure needs the loss sweep"):
        experiments.spec.load_spec(str(spec))


def test_bad_spec_exits_2_with_one_line(tmp_path):
    spec = tmp_path / "bad.toml"
    spec.write_text(TINY.format(runs="runs", steps=600).replace("max_rel_pos = 1", "max_rel_pos = -1"))
    broken = tmp_path / "broken.toml"
    broken.write_text("[train\n")
    for path, message in ((spec, "runs[0].max_rel_pos: must be >= 0"), (broken, "not TOML"),
                          (tmp_path / "missing.toml", "No such file")):
        res = subprocess.run(study_cmd(path), cwd=tmp_path, capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and res.stdout == ""
        assert res.stderr.count("\n") == 1 and res.stderr.startswith(f"avfleet study: error: {path}: ")
        assert message in res.stderr
    assert not (tmp_path / "runs").exists()


# -- through Ray ------------------------------------------------------------------------------------

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback(addr_hex: str) -> bool:
    """An address as /proc/net/{tcp,udp}{,6} write it: 127.0.0.0/8, ::1 or ::ffff:127.x."""
    v4 = addr_hex[-8:] if len(addr_hex) == 32 and addr_hex[:24] == "0000000000000000FFFF0000" else addr_hex
    if len(v4) == 8:
        return v4[6:8] == "7F"
    return addr_hex == "00000000000000000000000001000000"


def sockets(pid: int) -> list[tuple[str, str, str, str]]:
    """(table, local, remote, state) of every TCP and UDP socket process ``pid`` holds."""
    try:
        return rosenv.sockets(pid)
    except OSError:  # the process ended meanwhile
        return []


def descendants(pids: set[int]) -> set[int]:
    """``pids`` and every live process below them."""
    parent = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            parent[int(entry.name)] = int(stat[stat.rindex(")") + 2:].split()[1])
    found, grew = set(pids), True
    while grew:
        more = {p for p, pp in parent.items() if pp in found} - found
        found |= more
        grew = bool(more)
    return found


def mentions(text: str) -> list[int]:
    """PIDs of live processes whose command line holds ``text`` (the Ray head's own temp folder)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and entry.name != str(os.getpid()):
            try:
                if text in (entry / "cmdline").read_text():
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


@pytest.fixture
def ray_head():
    """A Ray head on 127.0.0.1 only (no dashboard, no usage reporting), in a session of its own; at
    teardown it is stopped by the PIDs it started and the test fails if any is left."""
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's unix sockets live under it
    port = free_port()
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0",
               # `ray start` swaps a node IP of 127.0.0.1 for the host's address unless the cluster is
               # declared local-only (Ray's switch for Windows and macOS, where that is the default)
               RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0",
               RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S="0")  # SIGTERM stops the node now, not after 30 s
    log = open(Path(temp) / "head.log", "w")
    head = subprocess.Popen([RAY, "start", "--head", "--block", "--node-ip-address", "127.0.0.1", "--port", str(port),
                             "--ray-client-server-port", str(free_port()), "--include-dashboard", "false",
                             "--disable-usage-stats", "--num-cpus", "2", "--object-store-memory", str(100 * 2 ** 20),
                             "--temp-dir", temp], env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while "Ray runtime started" not in (Path(temp) / "head.log").read_text():
            assert head.poll() is None, (Path(temp) / "head.log").read_text()[-3000:]
            assert time.monotonic() < deadline, "the Ray head did not start within 120 s"
            time.sleep(0.2)
        yield {"address": f"127.0.0.1:{port}", "pid": head.pid, "env": env, "temp": temp}
    finally:
        head.send_signal(signal.SIGTERM)  # `ray start --block` stops the processes it started
        deadline = time.monotonic() + 30
        while (session_members({head.pid}) or mentions(temp)) and time.monotonic() < deadline:
            time.sleep(0.2)
        left = sorted(set(session_members({head.pid}) + mentions(temp)))
        for pid in left:
            os.kill(pid, signal.SIGKILL)
        head.wait(timeout=10)
        log.close()
        shutil.rmtree(temp, ignore_errors=True)
        assert not left, f"Ray processes left after SIGTERM: {left}"


def test_study_through_a_ray_head_on_loopback(tmp_path, ray_head):
    spec = write_spec(tmp_path, 200)
    runs = tmp_path / "ray-runs"
    proc = subprocess.Popen(study_cmd(spec, "--ray-address", ray_head["address"], "--runs-dir", str(runs),
                                      "--json", str(tmp_path / "summary.json")),
                            cwd=tmp_path, env=ray_head["env"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    seen, outside, in_ray = set(), [], set()
    try:
        deadline = time.monotonic() + 300
        while proc.poll() is None:
            assert time.monotonic() < deadline, "the study did not finish within 300 s"
            ray_side = set(session_members({ray_head["pid"]}))
            for pid in descendants(ray_side | {proc.pid}):
                for table, local, remote, state in sockets(pid):
                    seen.add((table, local, state))
                    listening = table.startswith("udp") or state == "0A"
                    if not loopback(local.split(":")[0]) or not (listening or loopback(remote.split(":")[0])):
                        outside.append((pid, table, local, remote, state))
                if pid in ray_side:
                    try:
                        if " train " in (Path(f"/proc/{pid}/cmdline").read_text().replace("\0", " ")):
                            in_ray.add(pid)
                    except OSError:
                        pass
            time.sleep(0.3)
        out = proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out
    assert not outside, f"sockets off loopback: {outside}"
    assert any(state == "0A" for _, _, state in seen), "no listening socket seen: the check saw nothing"
    assert in_ray, "no training ran inside the Ray head's processes"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [(r["run"], r["state"], r["steps"]) for r in summary["runs"]] == [("k1_s0", "trained", 200),
                                                                             ("k1_s1", "trained", 200)]
    for run in ("k1_s0", "k1_s1"):
        d = runs / run
        assert (d / "trainer_state.pt").exists() and (d / "policy" / "policy.json").exists()
        assert [int(r["iteration"]) for r in rows(d / "progress.csv")] == [1, 2]
        assert (tmp_path / "tiny" / "logs" / run / "progress.csv").read_bytes() == (d / "progress.csv").read_bytes()
    table = (tmp_path / "tiny" / "tables" / "table.md").read_text()
    assert "| C = 3 | merge0 | 2 | " in table and "| IDM | merge0 | - | " in table
    # the table is the logs': regenerated without Ray or run folders, it is the same
    shutil.rmtree(runs)
    experiments.render.regenerate(experiments.spec.load_spec(str(spec)))
    assert (tmp_path / "tiny" / "tables" / "table.md").read_text() == table
