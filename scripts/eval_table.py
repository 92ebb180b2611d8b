"""The evaluation table: trained checkpoints against the IDM baseline, on held-out seeds.

    .venv/bin/python scripts/eval_table.py --runs runs/train --seed 1000 --episodes 5 \\
        --out docs/figures/eval_table    # writes eval_table.md and eval_table.json

Every ``<scenario>_<arch>_s<seed>/policy`` under --runs is evaluated (deterministic: the Gaussian
mean) with `avfleet eval` on --scenarios (default merge0 and merge2: its own scenario and the other one, the
paper's cross-context test), on traffic seeds seed..seed+episodes-1, which no training run used (training
seeds start at 10^8). Attention policies decide per vehicle, as the ROS fleet does; the MLP is
centralised. The IDM baseline runs on the same seeds. Where both architectures were trained on a
scenario, Welch's t and the Mann-Whitney U test (on ranks: one bad seed cannot carry it) compare
them over their training seeds.

``--with EARLIER.json`` adds the policies of an earlier run of this script (whose run folders may
be gone) to the table and the tests. It is refused unless it used the same held-out seeds and
episodes and its IDM baseline reproduces exactly, so both runs measured the same thing; a run
folder evaluated now replaces the earlier row of the same group and training seed.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from avfleet.report import RATIO_KEYS, mean_ci95  # noqa: E402

# The measures of the table and of the tests: the ones that count the whole demand first.
MEASURES = ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_speed", "return")
HEADERS = {"outflow_veh_per_hour": "outflow (veh/h)", "system_mean_speed": "system speed (m/s)",
           "insertion_backlog": "backlog (veh)", "mean_speed": "mean speed (m/s)", "return": "return"}


def run_json(args: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "r.json"
        subprocess.run([str(Path(sys.executable).with_name("avfleet")), *args, "--json", str(out)],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return json.loads(out.read_text())


def comparison_lines(table: dict, groups: list[str], scenarios: list[str], results: dict) -> list[str]:
    """Attention against the MLP trained on the same scenario: Welch's t and Mann-Whitney U over
    the training seeds, per evaluated scenario and measure (uncorrected for the several tests);
    also into ``results["comparisons"]``."""
    from scipy import stats

    lines, results["comparisons"] = [], []
    for g in groups:
        if not g.endswith("_attention") or g.replace("_attention", "_mlp") not in groups:
            continue
        mlp = g.replace("_attention", "_mlp")
        for scen in scenarios:
            a, b = table.get((g, scen), []), table.get((mlp, scen), [])
            if len(a) < 2 or len(b) < 2:
                continue
            for k in MEASURES:
                xa, xb = [r[k] for r in a], [r[k] for r in b]
                t, pv = stats.ttest_ind(xa, xb, equal_var=False)
                pu = stats.mannwhitneyu(xa, xb, alternative="two-sided").pvalue
                results["comparisons"].append({"attention": g, "mlp": mlp, "scenario": scen, "measure": k,
                                               "seeds": [len(a), len(b)], "t": float(t), "welch_p": float(pv),
                                               "mann_whitney_p": float(pu)})
                lines.append(f"| {g.split('_')[0]} | {scen} | {k} | {len(a)} vs {len(b)} | {t:.2f} | {pv:.3f} "
                             f"| {pu:.3f} |")
    if lines:
        lines = ["", "Attention against the MLP trained on the same scenario (Welch's t and Mann-Whitney U over "
                 "training seeds, uncorrected for the several tests; t > 0: attention ahead):", "",
                 "| trained on | evaluated on | measure | seeds | t | Welch p | Mann-Whitney p |",
                 "|---|---|---|---|---|---|---|", *lines]
    return lines


def earlier_policies(path: Path, results: dict) -> list[dict]:
    """The per-policy rows of an earlier evaluation, if it measured what this one measures."""
    earlier = json.loads(path.read_text())
    for k in ("seed", "episodes", "idm"):
        if earlier.get(k) != results[k]:
            sys.exit(f"eval_table: {path} is not comparable: its {k} is {earlier.get(k)!r}, this run's {results[k]!r}")
    return earlier["policies"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", default="runs/train")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--groups", default="merge0_attention,merge0_mlp,merge2_attention,merge2_mlp")
    ap.add_argument("--scenarios", default="merge0,merge2", help="where to evaluate (default merge0,merge2)")
    ap.add_argument("--out", default="docs/figures/eval_table")
    ap.add_argument("--with", dest="earlier", type=Path, metavar="JSON",
                    help="also count the policies of an earlier run of this script (same seeds and episodes)")
    args = ap.parse_args()
    common = ["--episodes", str(args.episodes), "--seed", str(args.seed)]

    scenarios = args.scenarios.split(",")
    results: dict = {"seed": args.seed, "episodes": args.episodes, "idm": {}, "policies": []}
    for scen in scenarios:
        r = run_json(["baseline", "--scenario", scen, "--no-progress", *common])
        results["idm"][scen] = {k: r[k] for k in (*MEASURES, "collisions")}
        print(f"IDM {scen}: outflow {r['outflow_veh_per_hour']:.0f} veh/h, system speed "
              f"{r['system_mean_speed']:.2f} m/s", file=sys.stderr)
    groups = args.groups.split(",")
    earlier = earlier_policies(args.earlier, results) if args.earlier else []
    for d in sorted(Path(args.runs).iterdir()):
        m = re.fullmatch(r"(.+)_s(\d+)", d.name)
        if not m or m.group(1) not in groups or not (d / "policy" / "policy.json").exists():
            continue
        for scen in scenarios:
            r = run_json(["eval", "--scenario", scen, "--policy", str(d / "policy"), "--no-progress", *common])
            results["policies"].append({"group": m.group(1), "train_seed": int(m.group(2)), "scenario": scen,
                                        "policy_hash": r["policy_hash"], "evaluation": r["evaluation"],
                                        **{k: r[k] for k in (*MEASURES, "collisions")}})
            print(f"{d.name} on {scen}: outflow {r['outflow_veh_per_hour']:.0f} veh/h, system speed "
                  f"{r['system_mean_speed']:.2f} m/s", file=sys.stderr)

    now = {(p["group"], p["train_seed"]) for p in results["policies"]}
    kept = [p for p in earlier if p["group"] in groups and (p["group"], p["train_seed"]) not in now]
    results["policies"] += kept
    if args.earlier:
        results["with"] = {"path": str(args.earlier), "policies": len(kept)}

    # One row per (trained on, arch, evaluated on): mean and 95% CI over the training seeds.
    table = defaultdict(list)
    for p in results["policies"]:
        table[(p["group"], p["scenario"])].append(p)
    def cell(k, rows, idm):
        mean, ci = mean_ci95([r[k] for r in rows])
        digits = 0 if k in ("outflow_veh_per_hour", "insertion_backlog") else 1 if k == "return" else 2
        text = f"{mean:.{digits}f}" + ("" if len(rows) < 2 else f" ± {ci:.{digits}f}")
        if k in RATIO_KEYS:
            text += f" ({mean / idm[k]:.2f}x)" if idm[k] else " (n/a)"
        return text

    lines = [f"Held-out traffic seeds {args.seed}..{args.seed + args.episodes - 1}, deterministic policies; "
             "mean ± 95% CI over training seeds (each the mean of its episodes), and in brackets the ratio to "
             "IDM on the same seeds."
             + (f" {len(kept)} of the policy rows are from {args.earlier} (same seeds and episodes; its IDM "
                "baseline reproduced exactly)." if args.earlier else ""), "",
             "| trained on / arch | evaluated on | seeds | "
             + " | ".join(HEADERS[k] for k in MEASURES) + " | collisions |",
             "|---|---|---|" + "---|" * len(MEASURES) + "---|"]
    for scen in scenarios:
        idm = results["idm"][scen]
        lines.append(f"| IDM baseline | {scen} | - | " + " | ".join(cell(k, [idm], idm) for k in MEASURES)
                     + f" | {idm['collisions']} |")
        for g in groups:
            rows = table.get((g, scen))
            if not rows:
                continue
            lines.append(f"| {g.replace('_', ' / ')} | {scen} | {len(rows)} | "
                         + " | ".join(cell(k, rows, idm) for k in MEASURES)
                         + f" | {sum(r['collisions'] for r in rows)} |")
    lines += comparison_lines(table, groups, scenarios, results)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(results, indent=2) + "\n")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
