"""`avfleet study SPEC.toml`: a whole study (trainings, evaluations, figures, tables) from one file.

    avfleet study studies/fig1b.toml [--workers N] [--runs-dir DIR] [--json PATH]
    avfleet study studies/fig1b.toml --ray-address HOST:PORT --runs-dir /shared/runs   # each run a Ray task
    avfleet study studies/fig1b.toml --figures-only        # every figure and table from the committed logs

The spec names groups of training runs (any `avfleet train` option, one run per seed), the held-out
evaluation and the figures and tables. The command trains what is missing (a run folder with a
trainer state resumes with ``--resume``; one that reached its budget is left alone), evaluates
every final policy and the IDM baseline with `avfleet eval` / `avfleet baseline` on the held-out
seeds, sweeps it over message loss with `avfleet sweep-loss` where the spec has a [sweep], copies
each finished run's logs (progress.csv, config.json, trainer_state.pt, the final policy) and every
evaluation's and sweep's JSON into the study folder, and then regenerates every figure (learning curves, mean and
95% CI over seeds; loss figures, experiments/loss_figure.py) and table (held-out evaluation and
training, Welch's t and Mann-Whitney U between groups) from that folder alone. Rerunning the same command after a kill
continues where it stopped. The spec's format is in docs/RESULTS.md ("Studies").

Each task is one `avfleet` command in its own process: locally up to ``--workers`` at once, or,
with ``--ray-address``, one Ray task each (a training asks Ray for as many CPUs as its rollout
workers), writing its run folder under ``--runs-dir`` on the node that runs it and sending the
logs back to this process, so the nodes need no shared disk unless an interrupted run is to
resume on another node.
"""

from __future__ import annotations

import argparse
import signal

from experiments.executors import LocalExecutor, RayExecutor
from experiments.plan import run_tasks
from experiments.render import regenerate, summary
from experiments.spec import load_spec
from fleet_launch import fleet_options


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("study", help="a study from one spec file: train what is missing, resume what was "
                                     "interrupted, evaluate, and regenerate its figures and tables")
    p.add_argument("spec", metavar="SPEC.toml", help="the study's spec (docs/RESULTS.md, 'Studies')")
    p.add_argument("--figures-only", action="store_true",
                   help="only regenerate the figures and tables, from the study folder's logs")
    p.add_argument("--workers", type=fleet_options.bounded_int(1), default=1,
                   help="tasks at once on this machine (default 1: a training already uses 2 cores); "
                        "a loss sweep through ROS always runs alone")
    p.add_argument("--ray-address", metavar="ADDR",
                   help="run each task on this Ray cluster (HOST:PORT of its head) instead of locally")
    p.add_argument("--runs-dir", metavar="DIR",
                   help="where the run folders are written (default: the spec's study.runs_dir, else "
                        "runs/studies/<spec name>); with --ray-address, a path on the nodes")
    p.add_argument("--json", metavar="PATH", help="also write the summary as JSON")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_study)


def cmd_study(args: argparse.Namespace) -> int:
    from fleet_contract import report

    json_out = fleet_options.json_path(args.json)
    study = load_spec(args.spec, args.runs_dir)
    runs_dir = study.runs_dir.absolute()
    results: list[dict] = []
    if not args.figures_only:
        study.folder.mkdir(parents=True, exist_ok=True)
        executor = RayExecutor(args.ray_address) if args.ray_address else LocalExecutor(args.workers)
        previous = signal.signal(signal.SIGTERM, _interrupt)  # `kill PID` stops the study as Ctrl-C does
        # A shell's background job starts with SIGINT ignored, and its children would inherit that:
        # the trainings must take the SIGINT an interrupt forwards to them
        signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            results = run_tasks(study, executor, runs_dir, not args.no_progress)
        finally:
            signal.signal(signal.SIGTERM, previous)
    made = regenerate(study)
    out = summary(study, runs_dir, results, made)
    print(f"study {study.spec}: {len(study.groups)} groups, {len(out['runs'])} runs; folder {study.folder}, "
          f"run folders {runs_dir}")
    print(report.format_table(["run", "steps", "budget", "state", "policy"],
                              [(r["run"], r["steps"], r["budget"], r["state"], r["policy_hash"] or "-")
                               for r in out["runs"]]))
    if not args.figures_only:
        print(f"tasks run: {out['tasks_run']} ({len(out['evaluated'])} evaluations), failed: {len(out['failed'])}")
    for f in out["failed"]:
        print(f"FAILED {f['task']}:\n{f['output']}")
    for what in ("written", "unchanged", "empty"):
        if made[what]:
            print(f"{what if what != 'empty' else 'no finished run yet'}: {', '.join(made[what])}")
    if json_out:
        report.write_json(json_out, out)
    return 1 if out["failed"] else 0


def _interrupt(signum, frame):
    raise KeyboardInterrupt
