#!/usr/bin/env python
"""The dense presets under IDM: AVs on the road at once against merge2's, and the IDM baseline's metrics.

Developer tool: it prints the dense presets' table in one go; tests/test_dense_presets.py checks its AV counts and `num_rl`,
`avfleet baseline` gives its other columns.

Runs the IDM baseline (`avfleet baseline`'s `run_idm`) of each scenario on seeds seed..seed+episodes-1
and prints the dense presets' table (CHANGELOG.md, "Older measurements"; docs/networks.md): AVs on the road
(the mean over control steps, averaged over the episodes, and its ratio to the first scenario's; the
most at once over every episode, which the presets' `num_rl` is set to), then the demand-counting
metrics as means over the episodes.

    .venv/bin/python scripts/dense_table.py --episodes 10 --json runs/dense/idm.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

COLUMNS = ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_delay_s", "mean_speed")


def main() -> int:
    from merge_scenario import get_scenario, network, run_idm
    from merge_scenario.config import DENSE_SCENARIOS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default=",".join(["merge2", *DENSE_SCENARIOS]),
                    help="comma-separated; the first is the 1x reference (default merge2 and the dense presets)")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="PATH", help="also write every episode's metrics as JSON")
    args = ap.parse_args()

    results = {}
    for name in args.scenarios.split(","):
        cfg = get_scenario(name)
        info = network.network_info(str(network.scenario_files(cfg).net))
        t = time.perf_counter()
        episodes = run_idm(cfg, range(args.seed, args.seed + args.episodes))
        results[name] = {"config": cfg.to_dict(), "highway_m": info.highway_route_length,
                         "s_per_episode": (time.perf_counter() - t) / args.episodes, "episodes": episodes}

    ref = statistics.mean(e["mean_avs"] for e in next(iter(results.values()))["episodes"])
    print("| scenario | ramps | AV share | highway (m) | AVs on the road, mean (x 1st) | max | `num_rl` | "
          "outflow (veh/h) | system speed (m/s) | backlog | delay (s) | mean speed (m/s) | s/episode |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, r in results.items():
        eps, cfg = r["episodes"], r["config"]
        mean_avs = statistics.mean(e["mean_avs"] for e in eps)
        means = [statistics.mean(e[k] for e in eps) for k in COLUMNS]
        print(f"| {name} | {cfg['ramps']} | {cfg['av_share']:g} | {r['highway_m']:.0f} | {mean_avs:.1f} "
              f"({mean_avs / ref:.2f}x) | {max(e['max_avs'] for e in eps)} | {cfg['num_rl']} | {means[0]:.0f} | "
              f"{means[1]:.2f} | {means[2]:.1f} | {means[3]:.1f} | {means[4]:.2f} | {r['s_per_episode']:.2f} |")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
