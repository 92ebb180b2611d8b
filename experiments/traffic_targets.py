"""A merge2 policy against the targets on random traffic (`avfleet check --traffic random`): on held-out
seeds under Poisson arrivals at every AV share of the headroom table, in-process (`avfleet eval`) and
through the ROS fleet (`avfleet run`), each against IDM on the same seeds, and on Flow's periodic
merge2 against a reference policy (the default before it) on the same seeds.

The targets:
- at merge2's own share (1/3): outflow >= 1.05x IDM's, system mean speed >= 1.20x, no collisions;
- at every share: outflow and system mean speed >= 1.00x IDM's, and at least half of the
  centralised upper bound's gain over IDM (its row of the headroom JSON, measured on the same seeds);
  a share whose upper bound is not measured cannot meet it;
- on Flow's periodic merge2: outflow and system mean speed no lower than the reference's.

A ratio target that no AV control measured at its share meets (the best of the headroom's AV rows:
the centralised upper bound and the bounded IDM) is above the measured headroom: its row says so
(``above_headroom``, that best ratio, and ``headroom_by``, whose it is) and aims at the headroom
instead (``at_headroom``: the policy's ratio at least that best one, to the two decimals the table
shows; a difference under 0.5% is well inside the 95% interval of ten episodes). Where the upper bound
gains nothing over IDM, half of its loss is no target: the gain target is then IDM's level (a gain of
at least 0), above the headroom when no AV control measured gains that, and aimed at the best gain
measured instead.
"""

from __future__ import annotations

from dataclasses import dataclass

from experiments import headroom
from experiments.targets import CheckError, avfleet_json

OWN_SHARE = 0.333
OWN = (("outflow_veh_per_hour", 1.05), ("system_mean_speed", 1.20))
EVERY = (("outflow_veh_per_hour", 1.00), ("system_mean_speed", 1.00))
GAIN_SHARE = 0.5  # of the upper bound's gain over IDM
PERIODIC = ("outflow_veh_per_hour", "system_mean_speed")
VIAS = ("eval", "run")
# The headroom's rows that AV control drives, and the names the table gives them.
AV_CONTROL = {headroom.UPPER_BOUND: "the upper bound", headroom.BOUNDED_IDM: "the bounded IDM"}


@dataclass(frozen=True)
class Held:
    """The held-out seeds, and the control steps per episode (None: merge2's)."""
    seed: int
    episodes: int
    horizon: int | None = None

    @property
    def seeds(self) -> list[int]:
        return list(range(self.seed, self.seed + self.episodes))

    def argv(self) -> list[str]:
        return ["--seed", str(self.seed), "--episodes", str(self.episodes),
                *(["--horizon", str(self.horizon)] if self.horizon is not None else [])]


def headroom_rows(res: dict | None, held: Held) -> dict[float, dict[str, dict]]:
    """share -> its AV-control rows (``AV_CONTROL``) of a headroom JSON (``avfleet headroom --json``), or
    {} when there is none; refused when the JSON is of other seeds, whose IDM is not the check's."""
    if res is None:
        return {}
    if res.get("seeds") != held.seeds or held.horizon is not None:
        raise CheckError(f"the headroom was measured on seeds {res.get('seeds')} of full episodes; this check "
                         f"runs seeds {held.seeds}" + (f" of {held.horizon} steps" if held.horizon else ""))
    return {float(s): {k: rows[k] for k in AV_CONTROL if k in rows}
            for s, rows in res["results"].items() if any(k in rows for k in AV_CONTROL)}


def _row(measure: str, value: float, against: float, target: str, ok: bool, ratio: float | None,
         above_headroom: float | None = None, headroom_by: str | None = None, at_headroom: bool | None = None) -> dict:
    """``above_headroom``: the best figure that AV control reached (a ratio to IDM, or a gain over it)
    where the target is above it, else None; ``headroom_by``: whose figure that is, and ``at_headroom``:
    whether the policy reaches it."""
    return {"measure": measure, "value": value, "against": against, "ratio": ratio, "target": target, "ok": ok,
            "above_headroom": above_headroom, "headroom_by": headroom_by, "at_headroom": at_headroom}


def _at(value: float, best: float) -> bool:
    """At the headroom: a ratio to IDM at least the headroom's, to the two decimals the table shows."""
    return round(value, 2) >= round(best, 2)


def reach(measured: dict[str, dict], measure: str) -> tuple[float, str] | None:
    """The best figure of ``measure`` among the AV-control rows measured, and whose it is (None: none)."""
    return max(((row[measure], name) for name, row in measured.items()), default=None)


def share_rows(r: dict, share: float, measured: dict[str, dict] | None) -> list[dict]:
    """The rows of one run at ``share`` (``measured``: its AV-control rows of the headroom, or None): the
    bounds on the ratio to IDM, the half-gain, collisions."""
    rows = []
    measured = measured or {}
    upper = measured.get(headroom.UPPER_BOUND)
    bounds = dict(EVERY) | (dict(OWN) if share == OWN_SHARE else {})
    for k, lo in bounds.items():
        ratio, idm = r["x_idm"][k], r["idm"][k]
        best = reach(measured, k) if idm else None
        above = best is not None and best[0] / idm < lo
        rows.append(_row(k, r[k], idm, f">= {lo:.2f}x IDM", ratio is not None and ratio >= lo, ratio,
                         *((best[0] / idm, best[1], _at(ratio, best[0] / idm)) if above else ())))
    for k, _ in EVERY:
        idm, value = r["idm"][k], r[k] - r["idm"][k]
        if upper is None:  # not measured: the target cannot be shown
            rows.append(_row(f"{k} gain", value, None, f">= {GAIN_SHARE:g} of the upper bound's", False, None))
            continue
        gain = upper[k] - idm
        need = GAIN_SHARE * max(gain, 0.0)  # half of a loss is no target: where it gains nothing, IDM's level
        figure, by = reach(measured, k)
        best = figure - idm
        # at the headroom as a ratio to IDM, to the same two decimals as the ratio rows
        at = _at(r[k] / idm, figure / idm) if idm else value >= best
        rows.append(_row(f"{k} gain", value, gain, f">= {GAIN_SHARE:g} of the upper bound's", value >= need,
                         value / gain if gain > 0 else None, *((best, by, at) if best < need else ())))
    rows.append(_row("collisions", r["collisions"], 0, "0", r["collisions"] == 0, None))
    return rows


def periodic_rows(r: dict, ref: dict) -> list[dict]:
    """Flow's periodic merge2: each measure no lower than the reference policy's on the same seeds."""
    rows = [_row(k, r[k], ref[k], ">= the reference's", r[k] >= ref[k], r[k] / ref[k] if ref[k] else None)
            for k in PERIODIC]
    return [*rows, _row("collisions", r["collisions"], 0, "0", r["collisions"] == 0, None)]


def runs(via: list[str]) -> list[tuple[str, float | None, str]]:
    """(what, share or None for Flow's periodic merge2, via) of every run, in the order of the table."""
    return [("policy", s, v) for s in headroom.SHARES for v in via] + [("policy", None, v) for v in via] + [
        ("reference", None, "eval")]


def run_one(policy: str, share: float | None, via: str, held: Held) -> dict:
    """One `avfleet eval` or `avfleet run` of ``policy`` with IDM on the same seeds."""
    command = ["eval", "--no-progress"] if via == "eval" else ["run"]
    sets = [] if share is None else ["--set", "inflow_process=poisson", "--set", f"av_share={share}"]
    return avfleet_json([*command, "--scenario", "merge2", "--policy", policy, *sets, *held.argv(), "--vs-idm"])


def check(policy: str, reference: str, via: list[str], held: Held, measured: dict[float, dict[str, dict]],
          progress=None) -> dict:
    """Every run and its rows (``measured``: the headroom's AV-control rows per share); ``progress(n)``
    after each run."""
    checks, ref = [], None
    for what, share, how in runs(via):
        r = run_one(reference if what == "reference" else policy, share, how, held)
        if what == "reference":
            ref = r
        else:
            checks.append({"traffic": "periodic" if share is None else "poisson", "av_share": share, "via": how,
                           "policy_hash": r["policy_hash"], "result": r})
        if progress is not None:
            progress(1)
    for c in checks:
        r = c.pop("result")
        c["rows"] = (periodic_rows(r, ref) if c["av_share"] is None
                     else share_rows(r, c["av_share"], measured.get(c["av_share"])))
    return {"seed": held.seed, "episodes": held.episodes, **({} if held.horizon is None else {"horizon": held.horizon}),
            "reference_hash": ref["policy_hash"],
            "upper_bound_shares": sorted(s for s, rows in measured.items() if headroom.UPPER_BOUND in rows),
            "checks": checks}


def missed(result: dict) -> int:
    return sum(not row["ok"] for c in result["checks"] for row in c["rows"])


def above_headroom(result: dict) -> int:
    """The missed targets that no AV control measured meets either."""
    return sum(not row["ok"] and row.get("above_headroom") is not None for c in result["checks"] for row in c["rows"])


def aimed(result: dict) -> tuple[int, int]:
    """The missed targets aimed at the headroom instead: how many the policy reaches, of how many."""
    at = [row["at_headroom"] for c in result["checks"] for row in c["rows"]
          if not row["ok"] and row["above_headroom"] is not None]
    return sum(at), len(at)


def _verdict(row: dict) -> str:
    if row["ok"]:
        return "PASS"
    best = row["above_headroom"]
    if best is None:
        return "FAIL"
    figure = f"gains {best:+.2f}" if row["measure"].endswith("gain") else f"is at {best:.3f}x"
    return (f"FAIL (above the headroom: {AV_CONTROL[row['headroom_by']]} {figure}); "
            f"at the headroom: {'PASS' if row['at_headroom'] else 'FAIL'}")


def _num(v: float | None) -> str:
    return "" if v is None else f"{v:.2f}"


def markdown(result: dict) -> list[str]:
    """The table: every target with its value, what it is against, the ratio and PASS or FAIL."""
    lines = [f"merge2's road, traffic seeds {result['seed']}..{result['seed'] + result['episodes'] - 1} (never used "
             "in training), deterministic policies; Poisson arrivals at each AV share against IDM on the same seeds "
             "(a gain row: the policy's gain over IDM against the centralised upper bound's, from the headroom), "
             f"and Flow's periodic merge2 against the reference policy {result['reference_hash']}; mean over the "
             "episodes" + (f"; {result['horizon']} control steps per episode" if "horizon" in result else "") + ".",
             "", "| policy | traffic | AV share | via | measure | value | against | ratio | target | |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for c in result["checks"]:
        share = "" if c["av_share"] is None else f"{c['av_share']:g}"
        for row in c["rows"]:
            against = "no upper bound measured" if row["against"] is None else _num(row["against"])
            ratio = "" if row["ratio"] is None else f"{row['ratio']:.2f}x"
            lines.append(f"| {c['policy_hash']} | {c['traffic']} | {share} | {c['via']} | {row['measure']} | "
                         f"{_num(row['value'])} | {against} | {ratio} | {row['target']} | {_verdict(row)} |")
    total = sum(len(c["rows"]) for c in result["checks"])
    above = above_headroom(result)
    met, of = aimed(result)
    return [*lines, "", f"{missed(result)} of {total} targets missed"
            + (f", {above} of them above the measured headroom (no AV control measured meets them)" if above else "")
            + (f"; aimed at the headroom instead, {met} of {of} met." if of else ".")]
