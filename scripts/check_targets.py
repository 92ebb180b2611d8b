"""The bundled default policies against their targets, on held-out traffic, against IDM on the same seeds.

    .venv/bin/python scripts/check_targets.py [--seed 5000] [--episodes 10] [--via eval,run] \\
        [--merge2 checkpoints/merge2_attention] [--merge0 checkpoints/merge0_attention] \\
        [--set FIELD=VALUE ...] [--out docs/figures/targets]      # writes targets.md and targets.json

Each default runs on its own scenario with `avfleet eval` (in-process, each AV deciding alone as the
fleet does) and `avfleet run` (the ROS fleet, lockstep, no loss), and on the other scenarios
(cross-context) with `avfleet eval`; every result carries `--vs-idm`, the IDM baseline on the same
seeds; `--set` changes a field of every scenario, policy and IDM alike (`--set inflow_process=poisson`:
Poisson inflows instead of Flow's periodic ones). Each target is a ratio to IDM (backlog: at most IDM's) or a count, and is printed with its
measured value and PASS or FAIL. Exits 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# (measure, lower bound of the ratio to IDM or None, upper bound or None)
OWN_TARGETS = {
    "merge2": [("outflow_veh_per_hour", 1.10, None), ("system_mean_speed", 1.40, None),
               ("insertion_backlog", None, 1.0), ("mean_speed", 1.5, None)],
    "merge0": [("outflow_veh_per_hour", 1.03, None), ("system_mean_speed", 1.20, None),
               ("insertion_backlog", None, 1.0)],
}
CROSS_TARGETS = [("outflow_veh_per_hour", 0.98, None), ("system_mean_speed", 1.10, None)]
CROSS = {"merge0": ("merge1", "merge2"), "merge2": ("merge0", "merge1")}


def avfleet_json(*args: str) -> dict:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "r.json"
        cmd = [str(Path(sys.executable).with_name("avfleet")), *args, "--json", str(out)]
        proc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        if proc.returncode != 0:
            sys.exit(f"check_targets: {' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
        return json.loads(out.read_text())


def check(result: dict, targets) -> list[dict]:
    rows = []
    for k, lo, hi in targets:
        ratio = result["x_idm"][k]
        if ratio is None:  # IDM's value is 0 (only a backlog can be): the policy must match it
            ok = result[k] <= 0
        else:
            ok = (lo is None or ratio >= lo) and (hi is None or ratio <= hi)
        bound = f">= {lo:.2f}x" if lo is not None else f"<= {hi:.2f}x"
        rows.append({"measure": k, "value": result[k], "idm": result["idm"][k], "ratio": ratio,
                     "target": bound, "ok": ok})
    rows.append({"measure": "collisions", "value": result["collisions"], "idm": result["idm"]["collisions"],
                 "ratio": None, "target": "0", "ok": result["collisions"] == 0})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=5000)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--via", default="eval,run", help="eval, run or both (default eval,run)")
    ap.add_argument("--merge2", default=str(REPO / "checkpoints" / "merge2_attention"))
    ap.add_argument("--merge0", default=str(REPO / "checkpoints" / "merge0_attention"))
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a scenario field for every run, e.g. inflow_process=poisson")
    ap.add_argument("--out", default=str(REPO / "docs" / "figures" / "targets"))
    args = ap.parse_args()
    common = ["--seed", str(args.seed), "--episodes", str(args.episodes), "--vs-idm",
              *(a for item in args.set for a in ("--set", item))]
    via = args.via.split(",")

    checks = []
    for trained, policy in (("merge2", args.merge2), ("merge0", args.merge0)):
        for how in via:
            if how == "eval":
                r = avfleet_json("eval", "--scenario", trained, "--policy", policy, "--no-progress", *common)
            else:
                r = avfleet_json("run", "--scenario", trained, "--policy", policy, "--out",
                                 tempfile.mkdtemp(prefix="check_targets_"), *common)
            checks.append({"policy": policy, "policy_hash": r["policy_hash"], "trained_on": trained,
                           "scenario": trained, "via": how, "rows": check(r, OWN_TARGETS[trained])})
            print(f"{trained} default via {how}: done", file=sys.stderr)
        for scen in CROSS[trained]:
            r = avfleet_json("eval", "--scenario", scen, "--policy", policy, "--no-progress", *common)
            checks.append({"policy": policy, "policy_hash": r["policy_hash"], "trained_on": trained,
                           "scenario": scen, "via": "eval", "rows": check(r, CROSS_TARGETS)})
            print(f"{trained} default on {scen}: done", file=sys.stderr)

    lines = [f"Traffic seeds {args.seed}..{args.seed + args.episodes - 1} (never used in training), "
             "deterministic policies, IDM on the same seeds; mean over the episodes"
             + (f"; scenario fields set: {', '.join(args.set)}" if args.set else "") + ".", "",
             "| policy (trained on) | evaluated on | via | measure | value | IDM | ratio | target | |",
             "|---|---|---|---|---|---|---|---|---|"]
    for c in checks:
        for row in c["rows"]:
            ratio = "" if row["ratio"] is None else f"{row['ratio']:.2f}x"
            lines.append(f"| {c['policy_hash']} ({c['trained_on']}) | {c['scenario']} | {c['via']} | {row['measure']} "
                         f"| {row['value']:.2f} | {row['idm']:.2f} | {ratio} | {row['target']} | "
                         f"{'PASS' if row['ok'] else 'FAIL'} |")
    failed = sum(not row["ok"] for c in checks for row in c["rows"])
    lines += ["", f"{failed} of {sum(len(c['rows']) for c in checks)} targets missed."]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"seed": args.seed, "episodes": args.episodes, "set": args.set,
                                                    "checks": checks}, indent=2) + "\n")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
