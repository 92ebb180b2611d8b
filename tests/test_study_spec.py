"""`avfleet study`'s spec, plan and render: figures and tables regenerated from hand-written logs, bit for
bit; variants evaluated with their fields set; the loss sweep's tasks; bad specs refused naming the field.

The studies run for real (locally, interrupted and resumed; the loss sweep; through a Ray head) and
the committed studies' figures are in test_study_runs.py."""

from __future__ import annotations

import csv
import json
import math
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from study_util import SWEEP, TINY, study_cmd, write_spec

import experiments.executors
import experiments.folder
import experiments.plan
import experiments.render
import experiments.spec
from experiments import headroom
from fleet_launch.commandline import CommandError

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


TIME_TO = """
[[time_to]]
name = "ttq"
title = "time to"
groups = ["k1", "k0"]
levels = [2, 5, 8, 10]
smooth = 2
"""


def test_time_to_quality_from_hand_written_logs_of_unfinished_runs(tmp_path):
    from training.ppo import PROGRESS_FIELDS

    spec = tmp_path / "hand.toml"
    spec.write_text(HAND.format(runs=tmp_path / "no-runs-here") + TIME_TO)
    study = experiments.spec.load_spec(str(spec))
    # no policy: the runs are unfinished, and count. k1: speed i at minute i; k0: 0.5 i every 30 s
    for g, scale, wall in (("k1", 1.0, 60), ("k0", 0.5, 30)):
        for seed in (0, 1, 2):
            d = study.folder / "logs" / f"{g}_s{seed}"
            d.mkdir(parents=True)
            with open(d / "progress.csv", "w", newline="") as f:
                w = csv.DictWriter(f, PROGRESS_FIELDS, restval="0")
                w.writeheader()
                for i in range(1, 11):
                    w.writerow({"iteration": i, "timesteps": 100 * i, "wall_s": wall * i, "system_mean_speed": scale * i})
    made = experiments.render.regenerate(study)
    assert str(study.folder / "tables" / "ttq.md") in made["written"]
    assert str(study.folder / "figures" / "ttq.png") in made["written"]
    table = (study.folder / "tables" / "ttq.md").read_text()
    # by hand, the mean of the last 2: k1 gives 1, 1.5, 2.5, ..., i - 0.5; k0 0.5, 0.75, 1.25, ..., 0.5 i - 0.25
    assert "| k1_s0 | 10 | 0.00M | 10.0 | 9.50 |" in table and "| k0_s2 | 10 | 0.00M | 5.0 | 4.75 |" in table
    cells = lambda c: " | ".join([c] * 3)  # noqa: E731  (three identical seeds)
    assert f"| 2 | C = 3 | {cells('3.0 (0.00M)')} | 3.0 | 1.00x |" in table  # iteration 3
    assert f"| 2 | C = 1 | {cells('2.5 (0.00M)')} | 2.5 | 0.83x |" in table  # iteration 5, at 150 s
    assert f"| 5 | C = 1 | {cells('not yet (> 5.0)')} | > 5.0 | > 0.83x |" in table  # against k1's 6.0
    assert f"| 8 | C = 1 | {cells('not yet (> 5.0)')} | > 5.0 | > 0.56x |" in table  # against 9.0
    assert f"| 10 | C = 3 | {cells('not yet (> 10.0)')} | > 10.0 | n/a |" in table
    assert f"| 10 | C = 1 | {cells('not yet (> 5.0)')} | > 5.0 | n/a |" in table  # two lower bounds: no ratio


@pytest.mark.parametrize("edit, message", [
    (("levels = [2, 5, 8, 10]", "levels = []"), "time_to[0].levels: must be a list of numbers"),
    (("levels = [2, 5, 8, 10]", "levels = [2, 'fast']"), "time_to[0].levels: must be a list of numbers"),
    (("smooth = 2", "smooth = 0"), "time_to[0].smooth: must be an integer >= 1, got 0"),
    (("smooth = 2", "smooth = 2\nmeasure = 'joy'"), "time_to[0].measure: unknown 'joy'"),
    (('name = "ttq"', 'name = "table"'), "time_to[0].name: a second figure or table named 'table'"),
    (('groups = ["k1", "k0"]', 'groups = ["k2"]'), "time_to[0].groups: unknown 'k2'"),
])
def test_bad_time_to_names_the_field(tmp_path, edit, message):
    assert_refused(tmp_path, HAND.format(runs="runs") + TIME_TO, edit, message)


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


# -- the loss sweep's tasks (figure 1c) ---------------------------------------------------------------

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


# -- the headroom ([headroom]: `avfleet headroom`, its centralised row from a global-view group) -----

HEADROOM = """
[[runs]]
name = "ub"
label = "upper bound"
view = "global"

[headroom]
seed = 5000
episodes = 1
upper_bound = "ub"
"""


def _headroom_study(tmp_path, text: str = HEADROOM):
    spec = tmp_path / "hr.toml"
    spec.write_text(HAND.format(runs=tmp_path / "runs").replace("\n[eval]", text.split("[headroom]")[0] + "\n[eval]")
                    + "\n[headroom]" + text.split("[headroom]")[1])
    return experiments.spec.load_spec(str(spec))


def _finish(study, run: str, content_hash: str) -> None:
    """A finished run in the study folder, by hand: its policy's hash and a progress row at its budget."""
    from training.ppo import PROGRESS_FIELDS

    d = study.folder / "logs" / run
    (d / "policy").mkdir(parents=True, exist_ok=True)
    (d / "policy" / "policy.json").write_text(json.dumps({"content_hash": content_hash}))
    with open(d / "progress.csv", "w", newline="") as f:
        w = csv.DictWriter(f, PROGRESS_FIELDS, restval="0")
        w.writeheader()
        w.writerow({"iteration": 1, "timesteps": study.group(run.rsplit("_s", 1)[0]).budget})


def test_the_headroom_is_measured_at_once_and_again_with_the_upper_bound_once_trained(tmp_path):
    study = _headroom_study(tmp_path)
    assert study.headroom == experiments.spec.Headroom("headroom", 5000, 1, "ub") and study.upper_bound_run() == "ub_s0"
    queue, later, _ = experiments.plan.plan(study, tmp_path / "runs")
    (first,) = [t for t in queue if t["kind"] == "headroom"]
    assert "ub_s0" in later and "--upper-bound" not in first["argv"] and first["inputs"] == {}
    assert first["argv"][:5] == ["headroom", "--seed", "5000", "--episodes", "1"]
    # the real command on one episode per row: its JSON goes to the study folder, the table follows
    res = experiments.executors.execute(first)
    assert res["state"] == "done", res.get("tail")
    experiments.folder.write_files(study.folder, res["files"])
    made = experiments.render.regenerate(study)
    table = (study.folder / "tables" / "headroom.md").read_text()
    assert str(study.folder / "tables" / "headroom.md") in made["written"]
    assert str(study.folder / "figures" / "headroom.png") in made["written"]
    assert (study.folder / "figures" / "headroom.png").read_bytes().startswith(b"\x89PNG")
    assert table.endswith("![the headroom](../figures/headroom.png)\n")
    assert "no centralised row yet (`ub` not trained)" in table
    assert table.count("not yet trained | | | | |") == 4 and "| 0.333 | the demand | 2100 | | 0 | 0 | |" in table
    for share in headroom.SHARES:
        assert f"| {share} | IDM | " in table and f"| {share} | road without the ramp | " in table
    queue, _, _ = experiments.plan.plan(study, tmp_path / "runs")
    assert not [t for t in queue if t["kind"] == "headroom"]  # measured: not again while ub trains
    # ub trained: the headroom again, with its final policy as the input of --upper-bound
    _finish(study, "ub_s0", "a" * 16)
    (again,) = [t for t in experiments.plan.pending_followups(study, "ub_s0") if t["kind"] == "headroom"]
    assert again["name"] == "headroom with ub_s0" and again["argv"][-2:] == ["--upper-bound", "{tmp}/policy"]
    assert list(again["inputs"]) == ["policy/policy.json"]
    queue, _, _ = experiments.plan.plan(study, tmp_path / "runs")
    assert [t["name"] for t in queue if t["kind"] == "headroom"] == ["headroom with ub_s0"]
    # its JSON with that policy's row is current; a retrained ub (another hash) makes it stale
    path = experiments.folder.headroom_path(study)
    res = json.loads(path.read_text())
    results = {s: {**rows, "centralised AV policy (global view)": rows["road without the ramp"]}
               for s, rows in res["results"].items()}
    path.write_text(json.dumps({**res, "results": results, "upper_bound": {"policy_hash": "a" * 16}}))
    assert not [t for t in experiments.plan.pending_followups(study, "ub_s0") if t["kind"] == "headroom"]
    # a JSON without a row the command measures today (one written before the bounded IDM) is stale
    current = path.read_text()
    older = json.loads(current)
    del older["results"]["0.2"][headroom.BOUNDED_IDM]
    path.write_text(json.dumps(older))
    assert [t["name"] for t in experiments.plan.pending_followups(study, "ub_s0")
            if t["kind"] == "headroom"] == ["headroom with ub_s0"]
    path.write_text(current)
    experiments.render.regenerate(study)
    table = (study.folder / "tables" / "headroom.md").read_text()
    assert "its centralised row the final policy of `ub_s0` (aaaaaaaaaaaaaaaa)" in table
    assert "not yet trained" not in table
    _finish(study, "ub_s0", "b" * 16)
    assert [t["name"] for t in experiments.plan.pending_followups(study, "ub_s0")
            if t["kind"] == "headroom"] == ["headroom with ub_s0"]
    # other seeds in the spec: the folder's JSON is not theirs, so no table and the rows again
    other = _headroom_study(tmp_path, HEADROOM.replace("seed = 5000", "seed = 6000"))
    assert experiments.render.render_headroom(other) is None


@pytest.mark.parametrize("edit, message", [
    (('upper_bound = "ub"', 'upper_bound = "k1"'), "headroom.upper_bound: group 'k1' is not a global-view policy"),
    (('upper_bound = "ub"', 'upper_bound = "nope"'), "headroom.upper_bound: unknown 'nope'"),
    (("episodes = 1\n", "episodes = 0\n"), "headroom.episodes: must be an integer >= 1, got 0"),
    (("seed = 5000", "seed = 100000000"), "headroom.seed: must be an integer in [0, 99999999]"),
    (("seed = 5000", 'name = "table"'), "table[0].name: a second figure or table named 'table'"),
    (("seed = 5000", "sed = 5000"), "headroom.sed: unknown key"),
])
def test_bad_headroom_names_the_field(tmp_path, edit, message):
    with pytest.raises(CommandError, match=re.escape(message)):
        _headroom_study(tmp_path, HEADROOM.replace(*edit))
