"""Benchmark: a full merge2 episode through the ROS fleet against the in-process fleet.

    .venv/bin/python scripts/bench_fleet.py [--policy CKPT] [--seed 0] [--pool 20[,8,...]] [--repeat 3] \
        [--out runs/bench_fleet]

Runs, in this order and on the same seed and checkpoint: the in-process decentralised episode
(`fleet_control.decentralised`, what `avfleet eval` does; `--repeat` times, the median is the baseline,
since one ~1 s episode on this VM varies by up to 30%), then `avfleet run` in lockstep in processes
mode and in threads mode. Prints each one's wall time, the ratio to the in-process time, the
control-loop latency (p50/p99) and the time from launch to the first step, and whether the
metrics are identical (they must be: lockstep with no loss is bit-for-bit parity).
Targets: processes mode <= 3x in-process, latency p99 < 20 ms, fleet ready < 10 s.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from avfleet.fleet_options import DEFAULT_POLICY
from merge_scenario.metrics import METRIC_KEYS

REPO = Path(__file__).resolve().parents[1]

INPROCESS = """
import json, sys, time
from avfleet.agent_cmd import load_policy
from fleet_control.comms import CommConfig
from merge_scenario import MergeSimulation, get_scenario
from fleet_control.decentralised import run_episode
policy = load_policy(sys.argv[1])
sim = MergeSimulation(get_scenario("merge2"))
walls = []
for _ in range(int(sys.argv[4])):
    t0 = time.perf_counter()
    res = run_episode(sim, policy, pool=int(sys.argv[3]), comm=CommConfig(), seed=int(sys.argv[2]))
    walls.append(time.perf_counter() - t0)
sim.close()
res["wall_s"] = sorted(walls)[len(walls) // 2]
res["walls_s"] = walls
print(json.dumps(res))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default=str(DEFAULT_POLICY))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pool", default="20", help="controller slots; a comma list benchmarks each (e.g. 20,8)")
    ap.add_argument("--repeat", type=int, default=3,
                    help="in-process episodes; their median wall time is the baseline (default 3)")
    ap.add_argument("--domain-id", type=int, default=61)
    ap.add_argument("--out", default="runs/bench_fleet")
    args = ap.parse_args()
    out = Path(args.out)
    avfleet = Path(sys.executable).with_name("avfleet")

    rows = []
    for pool in (int(p) for p in args.pool.split(",")):
        r = subprocess.run([sys.executable, "-c", INPROCESS, args.policy, str(args.seed), str(pool), str(args.repeat)],
                           capture_output=True, text=True, check=True)
        ref = json.loads(r.stdout.strip().splitlines()[-1])
        rows.append((f"in-process {pool}", ref["wall_s"], 1.0, None, None, None, True))
        walls = ", ".join(f"{w:.2f}" for w in ref["walls_s"])
        print(f"  (in-process, pool {pool}: {walls} s; median is the baseline)",
              file=sys.stderr)
        for mode in ("processes", "threads"):
            t0 = time.perf_counter()
            run_out = out / f"{mode}_pool{pool}"
            subprocess.run([str(avfleet), "run", "--scenario", "merge2", "--mode", mode, "--pool", str(pool),
                            "--seed", str(args.seed), "--policy", args.policy, "--domain-id", str(args.domain_id),
                            "--out", str(run_out)], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            total = time.perf_counter() - t0
            res = json.loads((run_out / "results.json").read_text())
            (ep,) = res["episodes"]
            same = all(ep[k] == ref[k] for k in METRIC_KEYS)
            lat = res["control_latency_ms"]
            rows.append((f"{mode} {pool}", res["wall_s"], res["wall_s"] / ref["wall_s"], lat["p50"], lat["p99"],
                         res["fleet_ready_s"], same))
            print(f"  ({mode}, pool {pool}: {total:.1f} s including start-up and shutdown)", file=sys.stderr)

    print(f"merge2, seed {args.seed}, policy {args.policy} (run, pool)")
    print(f"{'run':<14}{'episode s':>10}{'x in-proc':>10}{'p50 ms':>9}{'p99 ms':>9}{'ready s':>9}  same metrics")
    for name, wall, ratio, p50, p99, ready, same in rows:
        f = lambda v: "" if v is None else f"{v:.2f}"  # noqa: E731
        print(f"{name:<14}{wall:>10.2f}{ratio:>10.2f}{f(p50):>9}{f(p99):>9}{f(ready):>9}  {same}")
    print(f"in-process (last pool): mean speed {ref['mean_speed']:.3f} m/s, "
          f"outflow {ref['outflow_veh_per_hour']:.0f} veh/h, return {ref['return']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
