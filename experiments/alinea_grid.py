"""The grid search of ALINEA's set point and gain on training seeds (`avfleet tune-alinea`;
docs/networks.md, "Ramp metering"). Every (set point, gain) meters the ramp on the same training
traffic with the AVs on IDM; the score counts the whole demand as `avfleet tune`'s does: the mean
of the outflow's and the system mean speed's ratios to IDM without metering on the same seeds.
(`avfleet tune` searches the AV controllers' parameters; ALINEA is a scenario field, so its grid
is one of scenarios.)"""

from __future__ import annotations

import itertools

from fleet_contract import report
from merge_scenario import run_idm

SETPOINTS = (6.0, 8.0, 10.0, 12.0, 14.0, 16.0)  # % occupancy; IDM's loop reads 10-16% on merge2
GAINS = (35.0, 70.0, 140.0)                     # veh/h per %; Papageorgiou's 70 in the middle
KEYS = ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_speed")


def means(cfg, seeds: list[int]) -> dict:
    result = report.episodes_result(cfg.name, "idm", cfg.to_dict(), run_idm(cfg, seeds))
    return {k: result[k] for k in KEYS}


def score(row: dict, idm: dict) -> float:
    return (row["outflow_veh_per_hour"] / idm["outflow_veh_per_hour"]
            + row["system_mean_speed"] / idm["system_mean_speed"]) / 2


def grid(base, seeds: list[int], setpoints, gains, on_point=lambda row: None) -> tuple[dict, list[dict]]:
    """IDM unmetered, and every grid point's measures and score, best first."""
    idm = means(base, seeds)
    rows = []
    for setpoint, gain in itertools.product(setpoints, gains):
        cfg = base.replace(ramp_metering="alinea", alinea_setpoint=setpoint, alinea_gain=gain)
        row = {"alinea_setpoint": setpoint, "alinea_gain": gain, **means(cfg, seeds)}
        row["score"] = score(row, idm)
        rows.append(row)
        on_point(row)
    return idm, sorted(rows, key=lambda r: -r["score"])


def table(rows: list[dict]) -> str:
    return report.format_table(["set point %", "gain", "score", "outflow", "system speed", "backlog", "mean speed"],
                               [(r["alinea_setpoint"], r["alinea_gain"], f"{r['score']:.4f}",
                                 f"{r['outflow_veh_per_hour']:.0f}", f"{r['system_mean_speed']:.2f}",
                                 f"{r['insertion_backlog']:.1f}", f"{r['mean_speed']:.2f}") for r in rows])
