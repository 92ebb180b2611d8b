#!/usr/bin/env python
"""Benchmark: what one controller killed mid-episode costs the fleet, against clean runs.

    .venv/bin/python scripts/bench_fault.py [--repeats 3] [--pool 20] [--kill-after 0.33]

Alternates clean `avfleet run` episodes (merge2, lockstep, the bundled policy) with episodes in which
the controller of slot 0 is killed with SIGKILL a fraction ``--kill-after`` of a clean episode's
wall time after the fleet is ready; the launcher restarts it and the bridge rebinds its vehicle.
Prints each run, the median episode wall time of each kind and their ratio, the commands missing
and when the slot came back. The target (docs/RELIABILITY.md): at most 1.5x a clean run.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

AVFLEET = Path(sys.executable).with_name("avfleet")


def episode(pool: int, kill_at_s: float | None) -> dict:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "run"
        proc = subprocess.Popen([str(AVFLEET), "run", "--scenario", "merge2", "--pool", str(pool), "--out", str(out)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            if kill_at_s is not None:
                while not (out / "bridge.log").exists() or "fleet ready" not in (out / "bridge.log").read_text():
                    if proc.poll() is not None:
                        sys.exit("bench_fault: the fleet exited before it was ready")
                    time.sleep(0.05)
                time.sleep(kill_at_s)
                os.kill(json.loads((out / "pids.json").read_text())["agents"]["0"], signal.SIGKILL)
            if proc.wait(timeout=600) != 0:
                sys.exit(f"bench_fault: avfleet run failed ({proc.returncode})")
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                proc.wait()
        res = json.loads((out / "results.json").read_text())
        events = json.loads((out / "bridge" / "bridge.json").read_text())["slot_events"]
    back = [e["step"] - o["step"] for o, e in zip(events[::2], events[1::2])]
    return {"wall_s": res["wall_s"], "missing": res["commands_missing"], "restarts": len(res["controller_restarts"]),
            "steps_out": back[0] if back else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pool", type=int, default=20)
    ap.add_argument("--kill-after", type=float, default=0.33, help="fraction of a clean episode's wall time")
    args = ap.parse_args()
    os.environ.setdefault("ROS_DOMAIN_ID", "77")
    first = episode(args.pool, None)
    kill_at = args.kill_after * first["wall_s"]
    print(f"clean episode {first['wall_s']:.2f} s; killing slot 0's controller {kill_at:.2f} s after fleet ready",
          file=sys.stderr)
    runs = {"clean": [first], "killed": []}
    for r in range(args.repeats):
        for kind in ("killed", "clean") if r else ("killed",):
            runs[kind].append(episode(args.pool, kill_at if kind == "killed" else None))
            print(f"  {kind}: {runs[kind][-1]}", file=sys.stderr)
    clean = statistics.median(x["wall_s"] for x in runs["clean"])
    killed = statistics.median(x["wall_s"] for x in runs["killed"])
    print(f"merge2, pool {args.pool}, lockstep; median episode wall time of {len(runs['clean'])} clean and "
          f"{len(runs['killed'])} killed runs")
    print(f"clean   {clean:7.2f} s")
    print(f"killed  {killed:7.2f} s   ratio {killed / clean:.3f}   commands missing "
          f"{[x['missing'] for x in runs['killed']]}, steps until the slot was back {[x['steps_out'] for x in runs['killed']]}")
    return 0 if killed / clean <= 1.5 else 1


if __name__ == "__main__":
    sys.exit(main())
