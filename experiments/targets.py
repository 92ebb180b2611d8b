"""The bundled default policies against their targets (`avfleet check`): each default on its own
scenario in-process (`avfleet eval`, each AV deciding alone as the fleet does) and through the ROS
fleet (`avfleet run`, lockstep, no loss), and on the other scenarios (cross-context) in-process;
every result against IDM on the same seeds (`--vs-idm`). A target is a ratio to IDM (backlog: at
most IDM's) or a count (collisions: 0)."""

from __future__ import annotations

import json
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from experiments.executors import avfleet_command

# (measure, lower bound of the ratio to IDM or None, upper bound or None)
OWN_TARGETS = {
    "merge2": [("outflow_veh_per_hour", 1.10, None), ("system_mean_speed", 1.40, None),
               ("insertion_backlog", None, 1.0), ("mean_speed", 1.5, None)],
    "merge0": [("outflow_veh_per_hour", 1.03, None), ("system_mean_speed", 1.20, None),
               ("insertion_backlog", None, 1.0)],
}
CROSS_TARGETS = [("outflow_veh_per_hour", 0.98, None), ("system_mean_speed", 1.10, None)]
CROSS = {"merge0": ("merge1", "merge2"), "merge2": ("merge0", "merge1")}
VIAS = ("eval", "run")


class CheckError(RuntimeError):
    """A run of the check failed: the command and the end of its error output."""


@dataclass(frozen=True)
class Traffic:
    """The held-out seeds of every run and the scenario fields set for all of them."""
    seed: int
    episodes: int
    sets: tuple[str, ...]  # FIELD=VALUE, as `--set` takes them
    horizon: int | None = None  # None: each scenario's

    def argv(self) -> list[str]:
        return ["--seed", str(self.seed), "--episodes", str(self.episodes), "--vs-idm",
                *(a for item in self.sets for a in ("--set", item)),
                *(["--horizon", str(self.horizon)] if self.horizon is not None else [])]


def avfleet_json(argv: list[str]) -> dict:
    """The --json result of one `avfleet` command, run in its own process."""
    with tempfile.TemporaryDirectory(prefix="avfleet-check-") as d:
        out = Path(d) / "r.json"
        cmd = [*avfleet_command(), *argv, "--json", str(out)]
        if "run" == argv[0]:
            cmd += ["--out", str(Path(d) / "run")]
        proc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        if proc.returncode != 0:
            raise CheckError(f"avfleet {' '.join(argv)} failed:\n{proc.stderr[-2000:]}")
        return json.loads(out.read_text())


def check(result: dict, targets) -> list[dict]:
    """One row per target: the measured value, IDM's, their ratio, the bound and whether it holds."""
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


def runs(defaults: dict[str, str], via: list[str]) -> list[tuple[str, str, str, str]]:
    """(trained on, policy, scenario, via) of every run, in the order of the table."""
    out = []
    for trained, policy in defaults.items():
        out += [(trained, policy, trained, how) for how in via]
        out += [(trained, policy, scenario, "eval") for scenario in CROSS[trained]]
    return out


def run_check(trained: str, policy: str, scenario: str, via: str, traffic: Traffic, shown: str) -> dict:
    """One run of a default and its rows against the targets of where it runs."""
    command = ["eval", "--no-progress"] if via == "eval" else ["run"]
    r = avfleet_json([*command, "--scenario", scenario, "--policy", policy, *traffic.argv()])
    targets = OWN_TARGETS[trained] if scenario == trained else CROSS_TARGETS
    return {"policy": shown, "policy_hash": r["policy_hash"], "trained_on": trained, "scenario": scenario,
            "via": via, "rows": check(r, targets)}


def missed(checks: list[dict]) -> int:
    return sum(not row["ok"] for c in checks for row in c["rows"])


def markdown(checks: list[dict], traffic: Traffic) -> list[str]:
    """The table of every target with its value, IDM's, the ratio and PASS or FAIL, and the count missed."""
    lines = [f"Traffic seeds {traffic.seed}..{traffic.seed + traffic.episodes - 1} (never used in training), "
             "deterministic policies, IDM on the same seeds; mean over the episodes"
             + (f"; scenario fields set: {', '.join(traffic.sets)}" if traffic.sets else "")
             + (f"; {traffic.horizon} control steps per episode" if traffic.horizon is not None else "") + ".", "",
             "| policy (trained on) | evaluated on | via | measure | value | IDM | ratio | target | |",
             "|---|---|---|---|---|---|---|---|---|"]
    for c in checks:
        for row in c["rows"]:
            ratio = "" if row["ratio"] is None else f"{row['ratio']:.2f}x"
            lines.append(f"| {c['policy_hash']} ({c['trained_on']}) | {c['scenario']} | {c['via']} | {row['measure']} "
                         f"| {row['value']:.2f} | {row['idm']:.2f} | {ratio} | {row['target']} | "
                         f"{'PASS' if row['ok'] else 'FAIL'} |")
    return [*lines, "", f"{missed(checks)} of {sum(len(c['rows']) for c in checks)} targets missed."]


def result_json(checks: list[dict], traffic: Traffic) -> dict:
    horizon = {} if traffic.horizon is None else {"horizon": traffic.horizon}
    return {"seed": traffic.seed, "episodes": traffic.episodes, "set": list(traffic.sets), **horizon,
            "checks": checks}
