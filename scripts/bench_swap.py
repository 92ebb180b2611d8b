"""Benchmark: a live fleet-wide policy swap on a running merge2 fleet (lockstep, processes mode).

    .venv/bin/python scripts/bench_swap.py [--policy A] [--new-policy B] [--pool 20] [--swaps 3]

Starts `avfleet run` with policy A, waits until it is stepping, then asks `avfleet swap` for
policy B (then A, then B...) a few times. For each swap prints: the time from the request to
the first step driven by the new policy, the time the controllers took to validate and load,
and the bridge's collect time (the control-loop latency) of the step during which the swap
loaded, against the median of the normal steps. Target: no step slower than the
lockstep deadline while a swap loads.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from fleet_launch.fleet_options import DEFAULT_POLICY

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default=str(DEFAULT_POLICY))
    ap.add_argument("--new-policy", required=True)
    ap.add_argument("--pool", type=int, default=20)
    ap.add_argument("--swaps", type=int, default=3)
    ap.add_argument("--domain-id", type=int, default=62)
    ap.add_argument("--out", default="runs/bench_swap")
    args = ap.parse_args()
    out = Path(args.out)
    if (out / "bridge.log").exists():
        (out / "bridge.log").unlink()  # a previous run's "fleet ready" must not count
    avfleet = str(Path(sys.executable).with_name("avfleet"))
    deadline_s = 0.5
    # Three episodes, so the fleet is still stepping when the later swaps arrive.
    fleet = subprocess.Popen([avfleet, "run", "--scenario", "merge2", "--episodes", "3", "--pool", str(args.pool), "--policy",
                              args.policy, "--domain-id", str(args.domain_id), "--deadline", str(deadline_s),
                              "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while not (out / "bridge.log").exists() or "fleet ready" not in (out / "bridge.log").read_text():
            if fleet.poll() is not None:
                raise SystemExit("the fleet exited before it was ready")
            time.sleep(0.5)
        time.sleep(3)
        requests = []
        for i in range(args.swaps):
            policy = args.new_policy if i % 2 == 0 else args.policy
            t = time.time()
            r = subprocess.run([avfleet, "swap", "--policy", policy, "--domain-id", str(args.domain_id)],
                               capture_output=True, text=True)
            requests.append((t, r.returncode))
            time.sleep(2)
        fleet.wait(timeout=600)
    finally:
        if fleet.poll() is None:
            fleet.terminate()
            fleet.wait()
    bridge = json.loads((out / "bridge" / "bridge.json").read_text())
    # Swaps happen within one episode each (step numbers restart per episode): key on the wall clock.
    timing = {(ep, step): (wall, ms) for ep, step, wall, ms in bridge["step_timing"]}
    swap_keys = set()
    for s in bridge["swaps"]:
        s["episode"] = max((ep for (ep, st), (wall, _) in timing.items() if wall <= s["requested_wall"]), default=0)
        swap_keys.add((s["episode"], s["during_step"]))
    normal = [ms for key, (_, ms) in timing.items() if key not in swap_keys]
    print(f"merge2, pool {args.pool}, lockstep deadline {deadline_s * 1e3:.0f} ms; "
          f"normal step collect time: median {statistics.median(normal):.1f} ms, max {max(normal):.1f} ms")
    print("times to the first step driven by the new policy: from the `avfleet swap` call (includes that")
    print("process starting ROS and discovering the fleet), and from the bridge receiving the request")
    print(f"{'swap':<6}{'ok':<5}{'load ms':>9}{'from call ms':>14}{'from bridge ms':>16}{'swap step collect ms':>22}")
    for i, (s, (t_req, code)) in enumerate(zip(bridge["swaps"], requests)):
        first_new = timing.get((s["episode"], s["at_step"]), (float("nan"),))[0]
        print(f"{i:<6}{str(code == 0):<5}{s['load_ms']:>9.1f}{(first_new - t_req) * 1e3:>14.1f}"
              f"{(first_new - s['requested_wall']) * 1e3:>16.1f}{timing[(s['episode'], s['during_step'])][1]:>22.1f}")
    slowest = max(ms for _, ms in timing.values())
    print(f"slowest step overall: {slowest:.1f} ms ({'under' if slowest < deadline_s * 1e3 else 'OVER'} the deadline)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
