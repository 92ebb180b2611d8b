#!/usr/bin/env python
"""Benchmark: what recording a bag (`avfleet run --record`) costs a fleet episode.

    .venv/bin/python scripts/bench_record.py [--repeats 3] [--pool 20]

Alternates full merge2 episodes (the bundled policy, lockstep) with and without `--record`, and
prints the median episode wall time and control latency of each, their ratio, and the bag's size.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

AVFLEET = Path(sys.executable).with_name("avfleet")


def episode(pool: int, record: bool) -> dict:
    with tempfile.TemporaryDirectory() as d:
        cmd = [str(AVFLEET), "run", "--scenario", "merge2", "--pool", str(pool), "--out", f"{d}/run"]
        if record:
            cmd += ["--record", f"{d}/bag"]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        res = json.loads(Path(d, "run", "results.json").read_text())
        size = sum(f.stat().st_size for f in Path(d, "bag").iterdir()) if record else 0
    return {"wall_s": res["wall_s"], "p99_ms": res["control_latency_ms"]["p99"], "bag_mb": size / 1e6}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pool", type=int, default=20)
    args = ap.parse_args()
    os.environ.setdefault("ROS_DOMAIN_ID", "81")
    runs = {False: [], True: []}
    for r in range(args.repeats):
        for record in (False, True):
            runs[record].append(episode(args.pool, record))
            print(f"  repeat {r + 1} {'record' if record else 'plain'}: {runs[record][-1]}", file=sys.stderr)
    med = {k: {m: statistics.median(x[m] for x in v) for m in ("wall_s", "p99_ms", "bag_mb")} for k, v in runs.items()}
    print(f"merge2, pool {args.pool}, lockstep, 750 steps; medians of {args.repeats} alternated runs")
    print(f"without --record  {med[False]['wall_s']:6.2f} s  latency p99 {med[False]['p99_ms']:6.2f} ms")
    print(f"with --record     {med[True]['wall_s']:6.2f} s  latency p99 {med[True]['p99_ms']:6.2f} ms  "
          f"bag {med[True]['bag_mb']:.1f} MB   ratio {med[True]['wall_s'] / med[False]['wall_s']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
