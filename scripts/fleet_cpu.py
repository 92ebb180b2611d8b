#!/usr/bin/env python
"""CPU time of every fleet process over one `avfleet run` episode, per control step.

    .venv/bin/python scripts/fleet_cpu.py [--pool 20] [--out runs/fleet_cpu] [-- extra avfleet run options]

Starts `avfleet run --scenario merge2` (processes mode), reads each child's user+system CPU from
/proc/PID/stat while it runs, and prints, for the bridge and each controller slot, the CPU it used
from "fleet ready" to the end of the episode, in milliseconds per control step. docs/fleet.md
quotes it: where a fleet step's CPU goes (the bridge, bound controllers, idle ones).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def cpu_seconds(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pool", type=int, default=20)
    ap.add_argument("--out", default="runs/fleet_cpu")
    ap.add_argument("extra", nargs="*", help="more `avfleet run` options (after --)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("pids.json", "bridge.log"):
        (out / stale).unlink(missing_ok=True)
    avfleet = Path(sys.executable).with_name("avfleet")
    launcher = subprocess.Popen([str(avfleet), "run", "--scenario", "merge2", "--pool", str(args.pool),
                                 "--out", str(out), *args.extra], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    pids: dict[str, int] = {}
    last: dict[str, float] = {}
    at_ready: dict[str, float] | None = None
    while launcher.poll() is None:
        if not pids and (out / "pids.json").exists():
            try:
                j = json.loads((out / "pids.json").read_text())
                pids = {"bridge": j["bridge"]} | {f"slot {k}": v for k, v in j["agents"].items()}
            except (json.JSONDecodeError, KeyError):
                pass  # still being written
        for name, pid in pids.items():
            if (c := cpu_seconds(pid)) is not None:
                last[name] = c  # the last reading before the process exits
        if at_ready is None and pids and "fleet ready" in (out / "bridge.log").read_text():
            at_ready = dict(last)
        time.sleep(0.05)
    if launcher.returncode != 0 or at_ready is None:
        print(f"avfleet run failed (exit {launcher.returncode}); see {out}", file=sys.stderr)
        return 1
    res = json.loads((out / "results.json").read_text())
    steps = sum(ep["steps"] for ep in res["episodes"])
    used = {k: last[k] - at_ready.get(k, 0.0) for k in last}
    print(f"pool {args.pool}: episode wall {res['wall_s']:.2f} s, {steps} steps, "
          f"CPU {sum(used.values()):.2f} s ({sum(used.values()) / steps * 1e3:.2f} ms per step)")
    for name in sorted(used, key=lambda k: -used[k]):
        print(f"  {name:<10} {used[name]:6.2f} s  {used[name] / steps * 1e3:6.3f} ms/step")
    return 0


if __name__ == "__main__":
    sys.exit(main())
