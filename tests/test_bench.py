"""`avfleet bench`: the report it writes, the figures it derives, the targets it checks, bad input.
(Speeds themselves are never asserted: they are the benchmark's output, not a test's.)"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
from fleet_util import AVFLEET

from benchmarks import libsumo_episodes, load_watch, ray_rollouts, results, sections
from fleet_launch import fleet_options

ROOT = Path(__file__).resolve().parents[1]


def test_the_simulation_section_writes_the_report_and_its_json(tmp_path):
    md, js = tmp_path / "B.md", tmp_path / "b.json"
    notes = f"{results.NOTES_HEADING}\n\nWritten by hand, kept.\n"
    md.write_text("# Benchmarks\n\nold figures\n\n" + notes)
    r = subprocess.run([str(AVFLEET), "bench", "--settle", "0", "--quick", "--sections", "sim", "--out", str(md),
                        "--json", str(js)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(js.read_text())
    raw, idm = res["sim"]["libsumo"], res["sim"]["idm"]
    assert len(raw["runs"]) == len(idm["runs"]) == sections.Plan.of(True).repeats
    # the same traffic both ways, and the rate is the episode's steps over its median wall time
    assert {r["arrivals"] for r in raw["runs"]} == {r["arrivals"] for r in idm["runs"]}
    assert raw["steps_per_s"] == pytest.approx(750 / raw["wall_s"])
    text = md.read_text()
    assert f"Written by `avfleet bench --settle 0 --quick --sections sim --out {md} --json {js}`" in text
    assert f"{raw['steps_per_s']:.0f}" in text and "SUMO 1.28.0" in text
    assert res["targets"] == []  # no section with a target ran
    load = res["load"]["sim"]
    assert load["cores"] == os.cpu_count() and load["loadavg_after"] >= 0
    assert load["settled_s"] < 1  # --settle 0: no wait for the load average, loaded or not
    assert f"Load: average {load['loadavg_before']:.2f} before" in text
    assert text.endswith(notes) and "old figures" not in text


def test_compare_puts_every_headline_figure_beside_the_earlier_runs(tmp_path):
    now = {"machine": {"loadavg_start": [0.5, 0.4, 0.3]},
           "sim": {"libsumo": {"steps_per_s": 2000.0}, "idm": {"steps_per_s": 1500.0}},
           "scaling": {"merge2-x4": {"step_wall_ms": 40.0, "cpu_per_av_step_ms": 2.0, "latency_ms": {"p99": 60.0},
                                     "real_time_factor": 25.0}}}
    then = json.loads(json.dumps(now))
    then["sim"]["libsumo"]["steps_per_s"] = 4000.0  # halved: 100% in either direction
    then["sim"]["idm"]["steps_per_s"] = 1250.0  # 1.2x
    del then["scaling"]                         # figures the earlier run lacks are left out
    text = "\n".join(results.comparison(now, then, "old.json"))
    assert "| simulation: libsumo steps/s | 2000 | 4000 | 0.50 |" in text
    assert "| simulation: idm steps/s | 1500 | 1250 | 1.20 |" in text and "merge2-x4" not in text
    assert "Of 2 figures, half moved less than 60%, and the most 100%." in text
    js, md = tmp_path / "earlier.json", tmp_path / "B.md"
    js.write_text(json.dumps(then))
    r = subprocess.run([str(AVFLEET), "bench", "--settle", "0", "--quick", "--sections", "sim", "--out", str(md),
                        "--compare", str(js)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"## Against an earlier run ({js})" in md.read_text() and "| simulation: libsumo steps/s |" in r.stdout
    (tmp_path / "bad.json").write_text('{"sim": 3}')
    r = subprocess.run([str(AVFLEET), "bench", "--compare", str(tmp_path / "bad.json")], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "not the JSON of an avfleet bench run" in r.stderr, r.stderr


@pytest.mark.parametrize("args, message", [
    (["--sections", "sim,warp"], "--sections: unknown warp"),
    (["--out", "/nowhere/B.md"], "--out: directory /nowhere does not exist"),
    (["--policy", "/nowhere/ckpt"], "/nowhere/ckpt"),
])
def test_bad_options_are_refused_before_anything_runs(args, message, tmp_path):
    r = subprocess.run([str(AVFLEET), "bench", *args], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_targets_are_judged_from_the_figures():
    res = {"fleet": {"scenario": "merge2", "pool": 20, "modes": {"processes": {"latency_p99_ms": 19.9}}},
           "scaling": {"merge2": {"cpu_per_av_step_ms": 2.0, "latency_ms": {"p99": 10}, "real_time_factor": 60},
                       "merge2-x4": {"cpu_per_av_step_ms": 2.2, "latency_ms": {"p99": 50.0}, "real_time_factor": 20},
                       "merge2-x8": {"cpu_per_av_step_ms": 3.0, "latency_ms": {"p99": 90}, "real_time_factor": 10.0}},
           "train": {"ratio": 0.49, "cores": 2}}
    met = {t: ok for t, _, ok in results.targets(res)}
    assert list(met.values()) == [True, False, True, False, False]  # p99 50.0 is not < 50; 2.2 > 2.0; 49% < 50%


def test_the_throughput_table_gives_the_default_update_the_runs_own_and_collection_alone():
    def it(order, epochs, steps_per_s, collect):
        return {"update": {"minibatch_order": order, "update_epochs": epochs, "minibatch_steps": 128},
                "steps_per_s": steps_per_s, "collect_steps_per_s": collect, "steady_iterations": 2,
                "collect_s_per_iter": 15000 / collect, "update_s_per_iter": 15000 / steps_per_s - 15000 / collect}
    t = {"run": "r", "scenario": "merge2", "cores": 2, "libsumo_one_process": {"steps_per_s": 3600.0},
         "libsumo_all_cores": {"steps_per_s": 7200.0}, "train": it("by-width", 5, 2400.0, 3000.0), "ratio": 2400 / 7200,
         "run_update": it("random", 10, 1200.0, 3000.0)}
    text = "\n".join(results.train_rows(t))
    assert ("| training, the default update (5 epochs of minibatches by width of 128 steps; 2 rollout workers) | 2400 "
            "| **33%** |") in text
    assert "| training, the run's update (10 epochs of random minibatches of 128 steps; 2 rollout workers) | 1200 |" in text
    assert "| collection alone (its rollouts, no update) | 3000 | 42% |" in text
    assert "5 epochs of minibatches by width of 128 steps: collection 5.00 s, update 1.25 s." in text


def test_a_run_trained_before_minibatch_orders_is_timed_beside_the_default_update():
    from benchmarks import training_copy
    from training.config import PPOConfig

    run = training_copy.read_run(ROOT / "checkpoints" / "demand" / "merge2_attention_s0")
    assert run.config.minibatch_order == "random"  # its config.json predates the setting
    defaults = PPOConfig(timesteps=1, out="x")
    want = {k: getattr(defaults, k) for k in training_copy.UPDATE_SETTINGS if getattr(run.config, k) != getattr(defaults, k)}
    assert training_copy.default_update(run) == want and want["minibatch_order"] == "by-width"


def test_the_update_sections_padding_by_hand():
    import torch

    from benchmarks import update_cost

    # minibatches {1, 3} and {2, 2} AVs, each padded to its widest: tokens 2*3 + 2*2 over 8, pairs 2*9 + 2*4 over 18
    tokens, pairs = update_cost.padding(torch.tensor([1, 3, 2, 2]), torch.tensor([0, 1, 2, 3]), 2, 2)
    assert tokens == pytest.approx(10 / 8) and pairs == pytest.approx(26 / 18)
    assert update_cost.padding(torch.tensor([1, 3, 2, 2]), torch.tensor([0, 2, 3, 1]), 2, 2) == (1.25, pytest.approx(26 / 18))
    assert update_cost.padding(torch.tensor([2, 2, 2, 2, 9]), torch.tensor([0, 1, 2, 3, 4]), 2, 2) == (1.0, 1.0)  # 9 sits out


def test_pool_and_nodes_per_process_of_the_scaling_runs():
    from merge_scenario import get_scenario

    assert sections.scaling_pool("merge2") == (20, 5)
    pool, k = sections.scaling_pool("merge2-x8")
    assert pool == get_scenario("merge2-x8").num_rl and -(-pool // k) == sections.SCALING_PROCESSES
    assert sections._slots("agents 4-7") == 4 and sections._slots("agents 3") == 1


def test_memory_of_a_process_counts_shared_pages_once():
    rss, pss = sections.memory_kib(os.getpid())
    assert 0 < pss <= rss
    assert sections.memory_kib(2**22 + 7) is None  # no such process


@pytest.mark.ros
def test_a_fleet_run_is_watched_from_ready_to_end(ros_env, tmp_path):
    r = sections.fleet_run(tmp_path / "run", "merge2", 4, ("--policy", str(fleet_options.DEFAULT_POLICY)),
                        mode=("--mode", "processes", "--nodes-per-process", "2"), horizon=40)
    assert r["steps"] == 40 and r["av_steps"] > 0
    assert set(r["cpu_s"]) == {"bridge", "agents 0-1", "agents 2-3"} and all(v > 0 for v in r["cpu_s"].values())
    assert r["cpu_per_av_step_ms"] == pytest.approx(1e3 * r["cpu_total_s"] / r["av_steps"])
    assert r["real_time_factor"] == pytest.approx(40 * 1.0 / r["wall_s"])
    mem = r["memory_kib_per_controller"]
    assert 0 < mem["pss"] <= mem["rss"]


def test_the_denominator_is_libsumo_itself_and_runs_the_scenarios_traffic():
    """One process of the training denominator steps the same traffic as the project's simulation
    of the same seed (its arrivals), and its rate is its steps over its own wall time."""
    from merge_scenario import MergeSimulation, get_scenario

    one = libsumo_episodes.libsumo_parallel("merge2", 1, 1)
    (proc,) = one["processes"]
    assert proc["steps"] == 750 and proc["steps_per_s"] == pytest.approx(750 / proc["wall_s"])
    sim = MergeSimulation(get_scenario("merge2"))
    try:
        assert proc["arrivals"] == [sim.run_episode(None, 1000).arrivals]
    finally:
        sim.close()
    # the stepping loop is libsumo's own: no MergeSimulation in it
    import inspect
    assert "MergeSimulation" not in inspect.getsource(libsumo_episodes)


def _busy_outside_our_tree(n: int) -> list[int]:
    """``n`` busy loops reparented away from this process (a parent that exits at once), by PID."""
    import sys
    code = ("import os, subprocess, sys\n"
            f"ps = [subprocess.Popen([sys.executable, '-c', 'while True: pass'], stdin=subprocess.DEVNULL, "
            "stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) "
            f"for _ in range({n})]\n"
            "print(' '.join(str(p.pid) for p in ps), flush=True)\nos._exit(0)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    return [int(pid) for pid in r.stdout.split()]


def test_a_section_under_other_load_is_flagged_and_its_figures_say_so():
    import signal
    import time

    cores = os.cpu_count()
    pids = _busy_outside_our_tree(cores + 2)
    try:
        assert not set(pids) & load_watch.descendants(os.getpid())
        with load_watch.LoadWatch(every_s=0.1) as load:
            time.sleep(1.5)
    finally:
        for pid in pids:
            os.kill(pid, signal.SIGKILL)
    # every busy loop is runnable all the time (on the CPU or waiting for it)
    assert load.others_mean >= cores + 1 and load.loaded
    res = {"load": {"train": load.to_dict()}, "train": {"ratio": 0.6, "cores": cores}}
    ((_, shown, met),) = results.targets(res)
    assert shown == "60% (loaded machine)" and met
    assert "Measured on a loaded machine" in results.load_note(res, "train")[1]


def test_a_section_waits_for_the_load_average_to_fall_first(monkeypatch):
    loads = iter([5.0, 4.0, 1.5, 1.5, 1.5])
    monkeypatch.setattr(load_watch.os, "getloadavg", lambda: (next(loads), 0.0, 0.0))
    monkeypatch.setattr(load_watch.os, "cpu_count", lambda: 2)
    slept = []
    monkeypatch.setattr(load_watch.time, "sleep", slept.append)
    assert load_watch.settle(2, 60.0, poll_s=2.0) >= 0 and slept == [2.0, 2.0]  # 5.0 and 4.0 are above 2 cores
    loads = iter([9.0] * 1000)
    clock = iter(range(0, 10000, 30))
    monkeypatch.setattr(load_watch.time, "monotonic", lambda: next(clock))
    assert load_watch.settle(2, 60.0) >= 60  # never falls: gives up after max_s, and the section is flagged
    load = load_watch.SectionLoad(cores=2, loadavg_before=9.0, settled_s=60.0)
    assert load.loaded
    note = results.load_note({"load": {"x": {**load.to_dict(), "loadavg_after": 9.0}}}, "x")[1]
    assert note.startswith("After 60 s waiting for the load average to fall to the cores' count: Load: average 9.00")


def test_a_quiet_section_is_not_flagged():
    quiet = load_watch.SectionLoad(cores=2, loadavg_before=1.9, loadavg_after=3.5, others_runnable=[0, 1, 2])
    assert not quiet.loaded  # the bench's own load after it does not count; others' mean is 1
    assert load_watch.SectionLoad(cores=2, loadavg_before=2.1).loaded
    assert load_watch.SectionLoad(cores=2, loadavg_before=0.0, others_runnable=[3, 3]).loaded


def test_other_work_taking_a_core_from_a_section_that_wants_them_all_is_flagged():
    # a section on both cores and one busy program beside it: 3 runnable on 2 cores, a core lost
    assert load_watch.SectionLoad(cores=2, loadavg_before=0.5, ours_runnable=[2, 2], others_runnable=[1, 1]).loaded
    # the bench's own threads beyond the cores (the fleet's controllers) are its work, not contention
    assert not load_watch.SectionLoad(cores=2, loadavg_before=0.5, ours_runnable=[9, 11],
                                      others_runnable=[0, 0, 1, 0]).loaded
    # a section on one core beside one other program: the cores hold both
    assert not load_watch.SectionLoad(cores=2, loadavg_before=0.5, ours_runnable=[1, 1], others_runnable=[1, 1]).loaded
    assert load_watch.SectionLoad(cores=2, loadavg_before=0.5).to_dict()["ours_runnable_mean"] == 0.0


def test_the_watch_counts_the_sections_own_busy_threads_apart_from_others():
    import signal
    import sys
    import time

    cores = os.cpu_count()
    ours = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(cores)]
    others = _busy_outside_our_tree(1)
    try:
        with load_watch.LoadWatch(every_s=0.1) as load:
            time.sleep(1.5)
    finally:
        for p in ours:
            p.kill()
            p.wait()
        for pid in others:
            os.kill(pid, signal.SIGKILL)
    assert load.ours_mean >= cores - 0.5  # the sampler's own thread is not counted
    assert load.others_mean >= 0.9 and load.loaded


def test_the_expected_cluster_rate_adds_the_learners_update_to_the_workers_rollouts():
    # 1,000 steps/s a worker on 4 x 2 workers: 8,000 steps/s of rollouts; an iteration of 15,000
    # steps then takes 15,000 / 8,000 s of rollouts plus the 3 s update: 15,000 / 4.875 steps/s
    e = ray_rollouts.expected(1000.0, 4, 2, 15_000, 3.0)
    assert e["rollout_steps_per_s"] == 8000.0 and e["train_steps_per_s"] == pytest.approx(15_000 / 4.875)
    assert ray_rollouts.expected(1000.0, 1, 2, 15_000, None)["train_steps_per_s"] is None
    r = {"address": "127.0.0.1:6379", "per_worker_steps_per_s": 1000.0, "steps_per_iter": 15_000, "update_s": None,
         "rates": [{"workers": w, "episodes": 4, "steps_per_s": 1000.0 * w * (0.5 if w == 4 else 1)}
                   for w in ray_rollouts.WORKERS],
         "expected": [e]}
    text = "\n".join(ray_rollouts.markdown(r))
    assert "| 4 | 4 | 2000 | 500 | 2.00x |" in text and "| 4 x 2 | 8000 | 4875 |" not in text
    assert "| 4 x 2 | 8000 | 3077 |" in text


def test_the_ray_section_needs_a_cluster(tmp_path):
    r = subprocess.run([str(AVFLEET), "bench", "--sections", "ray", "--out", str(tmp_path / "B.md")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--sections ray: give the cluster with --ray-address HOST:PORT" in r.stderr
