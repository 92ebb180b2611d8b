#!/usr/bin/env python
"""Benchmark: the same jobs on an earlier revision of the code and on the working tree, alternated.

Developer tool: it times a change of the code (two revisions), which no installed command can see.

    .venv/bin/python scripts/bench_before_after.py --before REV [--repeats 3] [--jobs eval,train,fleet]

The earlier revision is checked out into a temporary git worktree and run with the same venv
(its packages first on PYTHONPATH), so only the code differs. Each job is one `avfleet` command;
the two revisions take turns, ``--repeats`` times each, and the table gives the median wall time of
each and their ratio (after / before). The jobs:

- eval: `avfleet eval` of the Flow-reward policy `flow/merge2_attention_s0`, 2 merge2 episodes, each AV deciding alone;
- train: `avfleet train`, merge2 attention, 4 iterations of 10 episodes of 150 steps, 2 workers, eager
  (torch.compile's on-disk cache would favour whichever revision compiled the same graphs last);
- fleet: `avfleet run`, a 150-step merge2 episode through the ROS fleet (20 controller processes);
  its control latency (p50/p99 of the time from a step's observations to each accepted command,
  as the bridge measures it) is reported too, as the median over the repeats.

The eval job's metrics are compared too: the two revisions must drive the same traffic.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
JOBS = {
    "eval": ["eval", "--scenario", "merge2", "--policy", str(REPO / "checkpoints/flow/merge2_attention_s0"), "--episodes", "2",
             "--seed", "5000", "--no-progress", "--json", "{out}/eval.json"],
    "train": ["train", "--scenario", "merge2", "--timesteps", "6000", "--horizon", "150", "--episodes-per-iter", "10",
              "--workers", "2", "--threads", "1", "--no-compile", "--no-progress", "--out", "{out}/train"],
    "fleet": ["run", "--scenario", "merge2", "--horizon", "150", "--out", "{out}/fleet", "--json", "{out}/fleet.json"],
}


def timed(tree: Path, job: str) -> tuple[float, dict | None]:
    env = dict(os.environ, PYTHONPATH=str(tree))
    with tempfile.TemporaryDirectory() as out:
        argv = [a.format(out=out) for a in JOBS[job]]
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "avfleet.cli", *argv], cwd=tree, env=env, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wall = time.perf_counter() - t
        result = json.loads(Path(out, f"{job}.json").read_text()) if job in ("eval", "fleet") else None
    return wall, result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", required=True, metavar="REV", help="the earlier revision (a commit, tag or branch)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--jobs", default="eval,train,fleet")
    args = ap.parse_args()
    jobs = args.jobs.split(",")
    with tempfile.TemporaryDirectory() as d:
        before = Path(d) / "before"
        subprocess.run(["git", "worktree", "add", "--detach", str(before), args.before], cwd=REPO, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            times = {(j, rev): [] for j in jobs for rev in ("before", "after")}
            metrics = {}
            latency = {rev: [] for rev in ("before", "after")}
            for r in range(args.repeats):
                for job in jobs:
                    for rev, tree in (("before", before), ("after", REPO)):
                        wall, res = timed(tree, job)
                        times[(job, rev)].append(wall)
                        if job == "fleet":
                            latency[rev].append(res["control_latency_ms"])
                        elif res is not None:
                            metrics[rev] = [(e["mean_speed"], e["outflow_veh_per_hour"], e["return"])
                                            for e in res["episodes"]]
                        print(f"  repeat {r + 1}: {job} {rev} {wall:.2f} s", file=sys.stderr)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(before)], cwd=REPO, check=True)
    print(f"before = {args.before}, after = the working tree; median wall time of {args.repeats} alternated runs")
    print(f"{'job':<8}{'before s':>10}{'after s':>10}{'ratio':>8}")
    for job in jobs:
        b, a = statistics.median(times[(job, "before")]), statistics.median(times[(job, "after")])
        print(f"{job:<8}{b:>10.2f}{a:>10.2f}{a / b:>8.3f}")
    if "fleet" in jobs:
        for q in ("p50", "p99"):
            b = statistics.median(x[q] for x in latency["before"])
            a = statistics.median(x[q] for x in latency["after"])
            print(f"{'latency ' + q:<16}{b:>7.2f} ms{a:>7.2f} ms{a / b:>8.3f}")
    if "eval" in jobs:
        same = metrics["before"] == metrics["after"]
        print(f"eval metrics (mean speed, outflow, return of each episode) identical: {same}")
        if not same:
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
