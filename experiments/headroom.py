"""The headroom at merge2's merge under Poisson arrivals (`avfleet headroom`; docs/RESULTS.md, "The
headroom"): for each AV share of merge2's road, on held-out seeds, IDM alone, IDM under the ALINEA
ramp meter (the scenario's tuned defaults), the road without the ramp's demand (`ramp_inflow=0`: its
entrance and the road without the merge's disturbance, the ceiling), every AV on the bounded IDM (the
humans' own model computed from its observation and acted within its ±1.5 m/s², what a policy that
learned to drive like IDM reaches) and the demand. Every figure
counts the whole demand, and every episode's system mean speed, mean waiting and arrivals are
checked against SUMO's own summary output. The centralised upper bound is the row of a global-view
policy (`avfleet train --view global`, training.global_view) evaluated in-process on the same seeds
and shares, its episodes checked against SUMO's summary alike, or a row "not yet trained"."""

from __future__ import annotations

from pathlib import Path

from fleet_contract import report
from merge_scenario import get_scenario, outputs, run_idm

SHARES = (0.1, 0.2, 0.333, 0.4)  # merge0's share up to 40%; merge2's own is 0.333
ROWS = {"IDM": {}, "IDM + ALINEA": {"ramp_metering": "alinea"}, "road without the ramp": {"ramp_inflow": 0}}
BOUNDED_IDM = "AVs on IDM within their bounds (bounded-idm)"
# Enough controller slots for every AV on the road at once (at most 33 at the densest draw of merge2's
# road), so that none is left to SUMO's IDM, whose accelerations the bounds do not limit.
BOUNDED_IDM_POOL = 64
UPPER_BOUND = "centralised AV policy (global view)"
MEASURED = (*ROWS, BOUNDED_IDM)  # the rows of every share without a policy
KEYS = ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_waiting", "mean_speed")
TOLERANCE = 0.005  # of SUMO's figure: the largest disagreement with its summary output


class SummaryMismatch(RuntimeError):
    """An episode's figure differs from SUMO's summary output of the same episode."""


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
                raise SummaryMismatch(f"{path}: {name} {ours} here, {theirs} in SUMO's summary")


def measure(cfg, seeds: list[int], folder: Path) -> dict:
    """The IDM episodes of ``cfg`` on ``seeds``, checked against SUMO's summary: mean and CI per measure."""
    episodes = run_idm(cfg, seeds, sumo_output=folder)
    check_against_summary(cfg, episodes, folder)
    return _row(report.episodes_result(cfg.name, "idm", cfg.to_dict(), episodes))


def measure_policy(policy, share: float, seeds: list[int], folder: Path) -> dict:
    """A policy's episodes at ``share`` (the IDM row's scenario) on ``seeds``, evaluated in-process and
    deterministic, checked against SUMO's summary: mean and CI per measure."""
    return _evaluated(policy, share, seeds, folder)


def measure_bounded_idm(share: float, seeds: list[int], folder: Path) -> dict:
    """Every AV on the bounded IDM (fleet_control.classical) at ``share`` on ``seeds``, each deciding alone
    as in the fleet, checked against SUMO's summary: mean and CI per measure."""
    from fleet_control.classical import ControllerSpec
    from fleet_control.comms import CommConfig

    return _evaluated(ControllerSpec.build("bounded-idm"), share, seeds, folder, (BOUNDED_IDM_POOL, CommConfig()))


def _evaluated(driver, share: float, seeds: list[int], folder: Path, fleet: tuple | None = None) -> dict:
    """``avfleet eval``'s episodes of ``driver`` at ``share`` on ``seeds``, checked against SUMO's summary."""
    from training.envs import EnvSpec
    from training.evaluate import evaluate

    spec = EnvSpec("merge2", scenario_sets(share))
    result = evaluate(driver, spec, len(seeds), seeds[0], sumo_output=folder, fleet=fleet)
    check_against_summary(spec.config(), result["episodes"], folder)
    return _row(result)


def _row(result: dict) -> dict:
    return {k: result[k] for k in KEYS} | {"ci95": {k: result["ci95"][k] for k in KEYS}}


def scenario_sets(share: float, **sets) -> dict:
    """The scenario fields of a row at ``share``: merge2's road under Poisson arrivals."""
    return {"inflow_process": "poisson", "av_share": share, **sets}


def folder_of(share: float, label: str) -> Path:
    """A row's SUMO output folder, under the command's --sumo-output."""
    return Path(f"share{share}") / label.replace(" ", "_").replace("+", "plus").replace("(", "").replace(")", "")


def row_configs():
    """(share, row label, its scenario, its SUMO output folder name) of every measured row, in table order."""
    for share in SHARES:
        for label, sets in ROWS.items():
            yield share, label, get_scenario("merge2", **scenario_sets(share, **sets)), folder_of(share, label)


def demand() -> float:
    base = get_scenario("merge2")
    return base.highway_inflow + base.ramp_inflow


def alinea_settings() -> dict:
    """The ALINEA fields of the scenario's defaults, which the metered rows run with."""
    return {k: v for k, v in get_scenario("merge2").to_dict().items() if k.startswith("alinea_")}


def cell(row: dict, k: str, idm: dict) -> str:
    d = 0 if k in ("outflow_veh_per_hour", "insertion_backlog") else 2
    return f"{row[k]:.{d}f} ± {row['ci95'][k]:.{d}f} ({row[k] / idm[k]:.2f}x)" if idm[k] else f"{row[k]:.{d}f}"


# The figure's rows (all but IDM, the reference line at 1): marker and colour each.
FIGURE_ROWS = {"IDM + ALINEA": ("s", "tab:green"), "road without the ramp": ("^", "tab:grey"),
               BOUNDED_IDM: ("o", "tab:orange"), UPPER_BOUND: ("D", "tab:blue")}
FIGURE_MEASURES = (("outflow_veh_per_hour", "outflow"), ("system_mean_speed", "system mean speed"))
# The top of the ratio axis: the road without the ramp's system speed (about 3x) sits on it, its value written.
FIGURE_TOP = 1.3


def render_png(results: dict, seeds: list[int]) -> bytes:
    """Each row's outflow and system mean speed as the ratio of its mean to IDM's at each share (the
    table's brackets), beside IDM's 1.0 line; a ratio above FIGURE_TOP sits on the top edge with its
    value written. No intervals: the JSON has each row's own, not the paired ratio's over the seeds."""
    from experiments.png import png_bytes, pyplot

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    shares = [float(s) for s in results]
    for ax, (k, name) in zip(axes, FIGURE_MEASURES):
        ax.axhline(1.0, color="black", lw=1, label="IDM")
        for label, (marker, colour) in FIGURE_ROWS.items():
            points = [(float(share), rows[label][k] / rows["IDM"][k]) for share, rows in results.items()
                      if label in rows]
            if not points:
                continue
            ax.plot([x for x, _ in points], [min(y, FIGURE_TOP) for _, y in points], marker=marker, color=colour,
                    lw=1, label=label, clip_on=False)
            for x, y in points:
                if y > FIGURE_TOP:
                    ax.annotate(f"{y:.1f}x", (x, FIGURE_TOP), textcoords="offset points", xytext=(0, -13),
                                ha="center", fontsize=8, color=colour)
        ax.set_xticks(shares, [f"{s:g}" for s in shares])
        ax.set_ylim(0.85, FIGURE_TOP)
        ax.set_xlabel("AV share")
        ax.set_ylabel(f"{name}, ratio to IDM's")
        ax.grid(alpha=0.3)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=5, fontsize=8, frameon=False)
    fig.suptitle(f"The headroom at merge2's merge under Poisson arrivals, seeds {seeds[0]}-{seeds[-1]}: the ratio "
                 "of each row's mean to IDM's", fontsize=10)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    return png_bytes(fig)


def table(results: dict, demand: float, seeds: list[int], upper_bound: str | None = None) -> list[str]:
    """The Markdown table; ``results`` maps each share to its rows' measures (as ``measure`` gives),
    the UPPER_BOUND row among them when a global-view policy was evaluated (``upper_bound`` names it)."""
    rows = (["the bounded-IDM row (every AV on it, each deciding alone)"]
            if any(BOUNDED_IDM in r for r in results.values()) else [])
    if upper_bound is not None:
        rows.append(f"the centralised row ({upper_bound}, evaluated in-process)")
    driven = "AVs on SUMO's IDM" + (f" but in {' and '.join(rows)}" if rows else "")
    lines = [f"Poisson arrivals on merge2's road, seeds {seeds[0]}-{seeds[-1]}, {driven}; mean ± 95% CI over "
             "the episodes, in brackets the ratio to IDM alone at the same share.", "",
             "| AV share | controller | outflow (veh/h) | system speed (m/s) | backlog (veh) | mean waiting | "
             "mean speed (m/s) |", "|---|---|---|---|---|---|---|"]
    for share, rows in results.items():
        idm = rows["IDM"]
        for label, row in rows.items():
            lines.append(f"| {share} | {label} | " + " | ".join(cell(row, k, idm) for k in KEYS) + " |")
        if UPPER_BOUND not in rows:
            lines.append(f"| {share} | {UPPER_BOUND} | not yet trained | | | | |")
        lines.append(f"| {share} | the demand | {demand:.0f} | | 0 | 0 | |")
    return lines
