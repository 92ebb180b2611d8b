"""A study's tasks: the trainings that are missing, and each finished run's evaluations and loss sweep
and the IDM baselines that the study folder does not hold yet; and the loop that runs them on an
executor (experiments.executors), writing each finished task's files into the study folder at once
(so a kill loses at most the tasks in flight)."""

from __future__ import annotations

import re
from pathlib import Path

from experiments.folder import (
    RESUME_FILES,
    eval_current,
    eval_path,
    finished_hash,
    headroom_current,
    headroom_path,
    logged_run,
    reached,
    read_json,
    sweep_current,
    sweep_path,
    write_files,
)
from experiments.spec import Group, HeldOutTraffic, Study, ppo_default

POLL_S = 2.0  # how often the progress view re-reads the running trainings' progress.csv


def train_task(study: Study, group: Group, seed: int, runs_dir: Path) -> dict:
    """A run's training. Where its run folder has no trainer state (a fresh checkout, another node)
    but the study folder logged one, the task carries the logged state, so that the run continues
    from it instead of starting again."""
    name = f"{group.name}_s{seed}"
    logged = study.folder / "logs" / name
    resumable = not (runs_dir / name / "trainer_state.pt").exists() and (logged / "trainer_state.pt").exists()
    return {"kind": "train", "name": name, "run_dir": str(runs_dir / name), "budget": group.budget,
            "argv": group.train_argv(seed), "threads": group.options.get("threads", ppo_default("threads")),
            "cpus": max(1, group.options.get("workers", ppo_default("workers"))),
            "inputs": {rel: (logged / rel).read_bytes() for rel in RESUME_FILES} if resumable else {}}


def _policy_inputs(study: Study, run: str) -> dict[str, bytes]:
    """A finished run's final policy from the study folder, as a task's input files."""
    policy = study.folder / "logs" / run / "policy"
    return {f"policy/{p.name}": p.read_bytes() for p in sorted(policy.iterdir()) if p.is_file()}


def eval_task(study: Study, run: str) -> list[dict]:
    """The evaluations of a finished run's final policy (taken from the study folder) on every scenario."""
    inputs = _policy_inputs(study, run)
    return [{"kind": "eval", "name": f"{run} on {scen}", "cpus": 1, "inputs": inputs,
             "argv": ["eval", *study.evaluation.scenario_argv(scen), "--policy", "{tmp}/policy",
                      "--json", "{tmp}/eval.json", "--no-progress"],
             "outputs": {str(eval_path(study, scen, run).relative_to(study.folder)): "{tmp}/eval.json"}}
            for scen in study.evaluation.scenarios]


def sweep_task(study: Study, run: str) -> dict:
    """The loss sweep of a finished run's final policy; through ROS its fleet gets a namespace of its
    own, so that sweeps running at once on one host and domain do not hear each other."""
    namespace = "study_" + re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9]", "_", run)).strip("_")
    ros = study.sweep.via == "ros"
    # a lockstep fleet that a busy machine slows past its gather timeout decides without a neighbour
    # and gives other figures, so locally a ROS sweep runs alone
    return {"kind": "sweep", "name": f"{run} loss sweep", "cpus": 2 if ros else 1, "alone": ros,
            "inputs": _policy_inputs(study, run),
            "argv": ["sweep-loss", *study.sweep.argv(), "--policy", "{tmp}/policy", "--out", "{tmp}/sweep",
                     "--json", "{tmp}/sweep.json", *(["--namespace", namespace] if ros else [])],
            "outputs": {str(sweep_path(study, run).relative_to(study.folder)): "{tmp}/sweep.json"}}


def headroom_task(study: Study, upper_run: str | None) -> dict:
    """`avfleet headroom` on the spec's seeds; with ``upper_run`` (a finished global-view run), its
    final policy fills the centralised row."""
    hr = study.headroom
    upper = [] if upper_run is None else ["--upper-bound", "{tmp}/policy"]
    return {"kind": "headroom", "name": "headroom" + (f" with {upper_run}" if upper_run else ""), "cpus": 1,
            "inputs": {} if upper_run is None else _policy_inputs(study, upper_run),
            "argv": ["headroom", "--seed", str(hr.seed), "--episodes", str(hr.episodes), "--sumo-output",
                     "{tmp}/sumo", "--json", "{tmp}/headroom.json", *upper],
            "outputs": {str(headroom_path(study).relative_to(study.folder)): "{tmp}/headroom.json"}}


def followups_per_run(study: Study) -> int:
    """The tasks each finished training is followed by: its evaluations and its loss sweep."""
    return (len(study.evaluation.scenarios) if study.evaluation else 0) + (1 if study.sweep else 0)


def pending_followups(study: Study, run: str) -> list[dict]:
    """The evaluations and the sweep of a finished run that the study folder does not hold for its
    current policy."""
    have = logged_run(study, run)["policy_hash"]
    todo = []
    if study.evaluation is not None:
        todo += [t for scen, t in zip(study.evaluation.scenarios, eval_task(study, run))
                 if not eval_current(study, eval_path(study, scen, run), have, scenario=scen)]
    if study.sweep is not None and sweep_current(study, run, have) is None:
        todo.append(sweep_task(study, run))
    if run == study.upper_bound_run() and headroom_current(study, have) is None:
        todo.append(headroom_task(study, run))
    return todo


def idm_task(study: Study, traffic: HeldOutTraffic, scenario: str, path: Path, name: str) -> dict:
    """IDM's baseline on ``traffic``'s seeds, written to ``path`` in the study folder: the held-out
    evaluation's, or the sweep's (its level in the loss figures: IDM does not communicate)."""
    return {"kind": "idm", "name": name, "cpus": 1, "inputs": {},
            "argv": ["baseline", *traffic.scenario_argv(scenario), "--json", "{tmp}/idm.json", "--no-progress"],
            "outputs": {str(path.relative_to(study.folder)): "{tmp}/idm.json"}}


def plan(study: Study, runs_dir: Path) -> tuple[list[dict], list[str], int]:
    """The tasks to start now (trainings and the evaluations that need no training), the runs whose
    evaluations follow their training, and how many tasks that makes in all."""
    trains, later, follow = [], [], []
    for group, seed in study.runs():
        run = f"{group.name}_s{seed}"
        if finished_hash(study, group, run) is None:
            trains.append(train_task(study, group, seed, runs_dir))
            later.append(run)
        else:
            follow += pending_followups(study, run)
    ev, sw = study.evaluation, study.sweep
    idms = [] if ev is None else [idm_task(study, ev, s, eval_path(study, s, "idm"), f"IDM on {s}")
                                  for s in ev.scenarios
                                  if not eval_current(study, eval_path(study, s, "idm"), None, scenario=s)]
    if sw is not None and not eval_current(study, sweep_path(study, "idm"), None, sw):
        idms.append(idm_task(study, sw, sw.scenario, sweep_path(study, "idm"),
                             f"IDM on {sw.scenario}, the sweep's seeds"))
    if study.headroom is not None:
        upper = study.upper_bound_run()
        # before the upper bound is trained, the rows of IDM, ALINEA and the road without the ramp
        res = read_json(headroom_path(study))
        of_seeds = res is not None and res.get("seeds") == study.headroom.seeds
        if (upper is None and headroom_current(study, None) is None) or (upper in later and not of_seeds):
            idms.append(headroom_task(study, None))
    per_run = followups_per_run(study)
    later = later if per_run or study.upper_bound_run() else []  # what follows a training
    total = len(trains) + len(idms) + len(follow) + len(later) * per_run
    return idms + follow + trains, later, total


def run_tasks(study: Study, executor, runs_dir: Path, progress: bool) -> list[dict]:
    """Run the study's tasks to the end; each finished task's files go into the study folder at once
    (so a kill loses at most the tasks in flight)."""
    from tqdm import tqdm

    queue, follow, total = plan(study, runs_dir)
    results = []
    bar = tqdm(total=total, unit="task", desc=f"study {study.spec.stem}", disable=not progress, dynamic_ncols=True)
    try:
        while queue or executor.running:
            while queue and executor.has_room(queue[0]):
                executor.submit(queue.pop(0))
            for res in executor.wait(POLL_S):
                results.append(res)
                write_files(study.folder, res.pop("files"))
                bar.update(1)
                if res["state"] == "failed":
                    bar.write(f"FAILED: {res['name']}\n{res['tail']}")
                if res["kind"] == "train" and res["name"] in follow:
                    todo = [] if res["state"] == "failed" else pending_followups(study, res["name"])
                    queue[:0] = todo  # its evaluations go first, so that results arrive run by run
                    bar.total -= followups_per_run(study) - len(todo)
            bar.set_postfix_str(_running_view(executor, runs_dir), refresh=True)
    except KeyboardInterrupt:
        bar.write("interrupted: stopping the running tasks (each training keeps its last finished iteration)")
        executor.interrupt()
        raise
    finally:
        bar.close()
    executor.close()
    return results


def _running_view(executor, runs_dir: Path) -> str:
    """The running tasks; a training with its steps so far where its folder can be read from here."""
    parts = []
    for task in executor.running.values():
        if task["kind"] == "train":
            parts.append(f"{task['name']} {reached(Path(task['run_dir']) / 'progress.csv')}/{task['budget']}")
        else:
            parts.append(task["name"])
    return ", ".join(parts)
