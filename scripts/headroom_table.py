"""The headroom at merge2's merge under Poisson arrivals (docs/RESULTS.md, "The headroom").

    .venv/bin/python scripts/headroom_table.py --episodes 10 --seed 5000 \\
        --sumo-output runs/headroom --json docs/figures/headroom_table.json --out docs/figures/headroom_table.md

For each AV share of merge2's road, on the held-out seeds: IDM alone, IDM under the ALINEA ramp
meter (the scenario's tuned defaults), the road without the ramp's demand (`ramp_inflow=0`: its
entrance and the road without the merge's disturbance, the ceiling) and the demand. Every figure
counts the whole demand (outflow, vehicles waiting to enter, system mean speed with a waiting
vehicle at 0 m/s), and every episode's system mean speed, mean waiting and arrivals are checked
against SUMO's own summary output (the script fails on a disagreement above 0.5%).
The centralised upper bound is a row "not yet trained".
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleet_contract import report  # noqa: E402
from merge_scenario import get_scenario, outputs, run_idm  # noqa: E402

SHARES = (0.1, 0.2, 0.333, 0.4)  # merge0's share up to 40%; merge2's own is 0.333
ROWS = {"IDM": {}, "IDM + ALINEA": {"ramp_metering": "alinea"}, "road without the ramp": {"ramp_inflow": 0}}
KEYS = ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_waiting", "mean_speed")
TOLERANCE = 0.005


def check_against_summary(cfg, episodes: list[dict], folder: Path) -> None:
    """Each episode's figures against SUMO's summary.xml of the same episode."""
    for k, ep in enumerate(episodes):
        path = folder / outputs.EPISODE_DIR.format(index=k, seed=ep["seed"]) / outputs.SUMMARY_FILE
        rows = outputs.read_summary(path)
        sumo = outputs.summary_metrics(rows, cfg.sim_step, every=cfg.control_dt, until=cfg.episode_seconds)
        arrived = rows[-1].arrived  # SUMO's running total at the episode's last step
        for name, ours, theirs in (("system_mean_speed", ep["system_mean_speed"], sumo.system_mean_speed),
                                   ("mean_waiting", ep["mean_waiting"], sumo.mean_waiting),
                                   ("arrivals", ep["arrivals"], arrived)):
            if abs(ours - theirs) > TOLERANCE * max(abs(theirs), 1.0):
                raise SystemExit(f"{path}: {name} {ours} here, {theirs} in SUMO's summary")


def measure(cfg, seeds: list[int], folder: Path) -> dict:
    episodes = run_idm(cfg, seeds, sumo_output=folder)
    check_against_summary(cfg, episodes, folder)
    result = report.episodes_result(cfg.name, "idm", cfg.to_dict(), episodes)
    return {k: result[k] for k in KEYS} | {"ci95": {k: result["ci95"][k] for k in KEYS}}


def cell(row: dict, k: str, idm: dict) -> str:
    d = 0 if k in ("outflow_veh_per_hour", "insertion_backlog") else 2
    return f"{row[k]:.{d}f} ± {row['ci95'][k]:.{d}f} ({row[k] / idm[k]:.2f}x)" if idm[k] else f"{row[k]:.{d}f}"


def table(results: dict, demand: float, seeds: list[int]) -> list[str]:
    lines = [f"Poisson arrivals on merge2's road, seeds {seeds[0]}-{seeds[-1]}, AVs on IDM; mean ± 95% CI over "
             "the episodes, in brackets the ratio to IDM alone at the same share.", "",
             "| AV share | controller | outflow (veh/h) | system speed (m/s) | backlog (veh) | mean waiting | "
             "mean speed (m/s) |", "|---|---|---|---|---|---|---|"]
    for share, rows in results.items():
        idm = rows["IDM"]
        for label, row in rows.items():
            lines.append(f"| {share} | {label} | " + " | ".join(cell(row, k, idm) for k in KEYS) + " |")
        lines.append(f"| {share} | centralised AV policy (global view) | not yet trained | | | | |")
        lines.append(f"| {share} | the demand | {demand:.0f} | | 0 | 0 | |")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=5000)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--sumo-output", type=Path, required=True, metavar="DIR")
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--out", type=Path, metavar="MD")
    args = ap.parse_args()
    seeds = [args.seed + i for i in range(args.episodes)]
    results: dict = {}
    for share in SHARES:
        results[share] = {}
        for label, sets in ROWS.items():
            cfg = get_scenario("merge2", inflow_process="poisson", av_share=share, **sets)
            folder = args.sumo_output / f"share{share}" / label.replace(" ", "_").replace("+", "plus")
            results[share][label] = measure(cfg, seeds, folder)
            print(f"share {share} {label}: {results[share][label]['outflow_veh_per_hour']:.0f} veh/h", flush=True)
    base = get_scenario("merge2")
    lines = table(results, base.highway_inflow + base.ramp_inflow, seeds)
    print("\n".join(lines))
    if args.out:
        args.out.write_text("\n".join(lines) + "\n")
    if args.json:
        report.write_json(args.json, {"seeds": seeds, "alinea": {k: v for k, v in base.to_dict().items()
                                                                 if k.startswith("alinea_")},
                                      "results": {str(s): r for s, r in results.items()},
                                      "command": " ".join(sys.argv)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
