"""Grid search of ALINEA's set point and gain on training seeds (docs/scenario.md, "Ramp metering").

    .venv/bin/python scripts/tune_alinea.py --scenario merge2 --set inflow_process=poisson \\
        --seed 100000000 --episodes 10 --json docs/figures/alinea_tuning.json

Every (set point, gain) of the grid meters the ramp on the same training traffic seeds with the AVs
on IDM; the score counts the whole demand as `avfleet tune`'s does: the mean of the outflow's and
the system mean speed's ratios to IDM without metering on the same seeds. (`avfleet tune` searches
the AV controllers' parameters, a ControllerSpec per grid point; ALINEA is a scenario field, so its
grid is one of scenarios.) Prints the table, best first.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleet_contract import report  # noqa: E402
from fleet_launch.commandline import parse_sets  # noqa: E402
from merge_scenario import get_scenario, run_idm  # noqa: E402

SETPOINTS = (6.0, 8.0, 10.0, 12.0, 14.0, 16.0)  # % occupancy; IDM's loop reads 10-16% on merge2
GAINS = (35.0, 70.0, 140.0)                     # veh/h per %; Papageorgiou's 70 in the middle
KEYS = ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_speed")


def floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(","))


def means(cfg, seeds: list[int]) -> dict:
    result = report.episodes_result(cfg.name, "idm", cfg.to_dict(), run_idm(cfg, seeds))
    return {k: result[k] for k in KEYS}


def score(row: dict, idm: dict) -> float:
    return (row["outflow_veh_per_hour"] / idm["outflow_veh_per_hour"]
            + row["system_mean_speed"] / idm["system_mean_speed"]) / 2


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="merge2")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    ap.add_argument("--seed", type=int, default=100_000_000, help="first training seed (default 10^8)")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--setpoints", type=floats, default=SETPOINTS, metavar="O1,O2,...", help="set points (%%)")
    ap.add_argument("--gains", type=floats, default=GAINS, metavar="K1,K2,...", help="gains (veh/h per %%)")
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args()
    base = get_scenario(args.scenario, **parse_sets(args.set))
    seeds = [args.seed + i for i in range(args.episodes)]
    idm = means(base, seeds)
    rows = []
    for setpoint, gain in itertools.product(args.setpoints, args.gains):
        cfg = base.replace(ramp_metering="alinea", alinea_setpoint=setpoint, alinea_gain=gain)
        row = {"alinea_setpoint": setpoint, "alinea_gain": gain, **means(cfg, seeds)}
        row["score"] = score(row, idm)
        rows.append(row)
        print(f"set point {setpoint:5.1f}  gain {gain:5.0f}  score {row['score']:.4f}", flush=True)
    rows.sort(key=lambda r: -r["score"])
    print(report.format_table(["set point %", "gain", "score", "outflow", "system speed", "backlog", "mean speed"],
                              [(r["alinea_setpoint"], r["alinea_gain"], f"{r['score']:.4f}",
                                f"{r['outflow_veh_per_hour']:.0f}", f"{r['system_mean_speed']:.2f}",
                                f"{r['insertion_backlog']:.1f}", f"{r['mean_speed']:.2f}") for r in rows]))
    print(f"IDM without metering: {idm}")
    if args.json:
        report.write_json(args.json, {"scenario": base.to_dict(), "seeds": seeds, "idm": idm, "grid": rows,
                                      "command": " ".join(sys.argv)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
