#!/usr/bin/env python
"""Check a fleet run against the in-process fleet, episode by episode.

    .venv/bin/python scripts/fleet_parity.py RESULTS.json [--policy CKPT] [--loss P] [--comm-range M] \
        [--comm-seed S] [--comm SPEC]

RESULTS.json is what `avfleet run --json` (or `--out DIR`, as DIR/results.json) wrote. For every
episode it replays the same seed and episode index in-process (`fleet_control.decentralised`, what
`avfleet eval` does) with the same scenario settings, policy, pool and communication options
(give `--policy` and the comm options the run was started with; the results file keeps the
policy's hash and the comms only as text, and both are checked), and compares every episode
metric (EpisodeMetrics: outflow, backlog, system and mean speed, delay, return, ...), which are
equal to the last bit when the run was in lockstep and every command arrived in time. Prints one
line per episode that differs and a total; exits 1 if any differs, 2 if the run cannot be replayed
(free-run, another policy or other comms).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from merge_scenario.metrics import METRIC_KEYS as KEYS


def main() -> int:
    from fleet_launch import fleet_options

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", type=Path)
    ap.add_argument("--policy", default=str(fleet_options.DEFAULT_POLICY))
    fleet_options.add_comm(ap)
    args = ap.parse_args()
    res = json.loads(args.results.read_text())
    if res.get("sync") != "lockstep":
        print(f"{args.results}: a {res.get('sync')} run; only lockstep runs reproduce the in-process fleet",
              file=sys.stderr)
        return 2
    comm = fleet_options.comm_config(args)
    if comm.describe() != res.get("comm"):
        print(f"the run's comms were {res.get('comm')!r}; these options give {comm.describe()!r}", file=sys.stderr)
        return 2

    from tqdm import tqdm

    from fleet_control.decentralised import run_episode
    from fleet_launch.drivers import load_policy
    from merge_scenario import MergeSimulation, ScenarioConfig

    policy = load_policy(args.policy)
    if policy.policy_hash != res["policy_hash"]:
        print(f"{args.policy} is {policy.policy_hash}; the run used {res['policy_hash']}", file=sys.stderr)
        return 2
    sim = MergeSimulation(ScenarioConfig.from_dict(res["config"]))
    differ = 0
    try:
        for ep in tqdm(res["episodes"], desc="in-process replay", unit="episode", file=sys.stderr):
            ref = run_episode(sim, policy, pool=res["pool"], comm=comm, seed=ep["seed"], episode=ep["episode"])
            keys = [k for k in KEYS if ep[k] != ref[k]]
            if keys:
                differ += 1
                print(f"episode {ep['episode']} (seed {ep['seed']}): fleet "
                      + ", ".join(f"{k} {ep[k]!r}" for k in keys) + "; in-process "
                      + ", ".join(f"{k} {ref[k]!r}" for k in keys)
                      + f"; commands missing {ep['commands_missing']}")
    finally:
        sim.close()
    n = len(res["episodes"])
    print(f"{n - differ} of {n} episodes identical to the in-process fleet")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
