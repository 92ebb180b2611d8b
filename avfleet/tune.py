"""`avfleet tune`: a grid search of the rule-based controllers' parameters on training seeds.

    avfleet tune --scenarios merge0,merge1,merge2 --controllers follower-stopper,pi-saturation \\
        --seed 100000000 --episodes 5 --out checkpoints/classical [--json PATH]

For each scenario and controller, every point of the controller's grid (``GRIDS``: its main
parameter's values, crossed with a few settings of the others) drives the AVs on the same training
traffic seeds (seed .. seed+episodes-1; training runs use seeds from 10^8, the held-out ones lie
below), each AV deciding alone as the fleet does; then the main parameter is refined halfway to
its grid neighbours around the best point. The score counts the whole demand: the mean of the
outflow's and the system mean speed's ratios to IDM on the same seeds (``--objective`` picks one
of them alone). The best point of each is written as ``OUT/<scenario>_<controller>.toml`` with a
``[tuned]`` table (seeds, score, figures, command), which ``--controller`` takes by path, and
every point evaluated goes to ``OUT/tune.json``.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import NamedTuple

from fleet_contract import report
from fleet_launch import fleet_options
from fleet_launch.commandline import CommandError


class Grid(NamedTuple):
    main: str                       # the parameter refined after the grid
    values: tuple[float, ...]       # its grid values, ascending
    variants: tuple[dict, ...]      # settings of the other parameters, each crossed with every value


# FollowerStopper: the desired speed, with the paper's bands and with bands a half and a quarter
# as wide (closer following). PI with saturation: the catch-up speed up to its bound, over the
# paper's averaging window and longer ones.
GRIDS = {
    "follower-stopper": Grid("v_des", (6.0, 10.0, 14.0, 18.0, 22.0, 26.0, 30.0),
                             ({}, {"dx1_0": 2.25, "dx2_0": 2.625, "dx3_0": 3.0},
                              {"dx1_0": 1.125, "dx2_0": 1.3125, "dx3_0": 1.5})),
    "pi-saturation": Grid("v_catch", (1.0, 3.0, 6.0, 10.0),
                          ({"window_s": 38.0}, {"window_s": 90.0}, {"window_s": 240.0})),
}
OBJECTIVES = {"both": ("outflow_veh_per_hour", "system_mean_speed"), "outflow": ("outflow_veh_per_hour",),
              "system-speed": ("system_mean_speed",)}
FIGURES = ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_speed")
REFINEMENTS = 2  # points of the main parameter's refinement, one each side of the best


def register(sub: argparse._SubParsersAction) -> None:
    from training.config import TRAIN_SEED_BASE

    p = sub.add_parser("tune", help="grid-search the rule-based controllers' parameters on training seeds")
    p.add_argument("--scenarios", default="merge0,merge1,merge2", help="comma-separated (default merge0,merge1,merge2)")
    p.add_argument("--controllers", default=",".join(GRIDS), help=f"comma-separated (default {','.join(GRIDS)})")
    p.add_argument("--seed", type=fleet_options.bounded_int(0, fleet_options.SEED_MAX), default=TRAIN_SEED_BASE,
                   help=f"traffic seed of the first episode (default {TRAIN_SEED_BASE}, the first training seed)")
    p.add_argument("--episodes", type=fleet_options.bounded_int(1), default=5,
                   help="episodes per grid point (default 5)")
    fleet_options.add_horizon(p)
    p.add_argument("--objective", choices=list(OBJECTIVES), default="both",
                   help="both: the mean of the outflow's and the system speed's ratios to IDM (default)")
    p.add_argument("--values", metavar="V1,V2,...",
                   help="the main parameter's grid values instead of the default ones (one controller only)")
    p.add_argument("--no-refine", action="store_true", help="the grid only, no refinement of the main parameter")
    p.add_argument("--pool", type=fleet_options.bounded_int(0), default=20, help="controller slots (default 20)")
    p.add_argument("--out", required=True, metavar="DIR", help="where the tuned spec files and tune.json go")
    p.add_argument("--json", metavar="PATH", help="also write tune.json's content to PATH")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def _list(text: str, known, what: str) -> list[str]:
    items = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in items if x not in known]
    if not items or bad or len(set(items)) != len(items):
        raise CommandError(f"--{what}: {text!r}; give distinct names from {', '.join(known)}")
    return items


def _values(text: str) -> tuple[float, ...]:
    try:
        values = tuple(sorted({float(v) for v in text.split(",") if v.strip()}))
    except ValueError:
        raise CommandError(f"--values: not a list of numbers: {text!r}") from None
    if not values:
        raise CommandError("--values: empty")
    return values


def score(result: dict, idm: dict, objective: str) -> float:
    """The mean ratio to IDM of the objective's measures (means over the same seeds)."""
    keys = OBJECTIVES[objective]
    return sum(result[k] / idm[k] for k in keys) / len(keys)


def refinements(grid: Grid, best: float, low: float, high: float) -> list[float]:
    """Halfway from ``best`` to each of its grid neighbours (or by half the nearest spacing at an
    end), inside the parameter's bounds."""
    values = grid.values
    if len(values) < 2:
        return []
    i = values.index(best) if best in values else min(range(len(values)), key=lambda j: abs(values[j] - best))
    lo_step = (values[i] - values[i - 1]) / 2 if i > 0 else (values[1] - values[0]) / 2
    hi_step = (values[i + 1] - values[i]) / 2 if i + 1 < len(values) else (values[-1] - values[-2]) / 2
    return [v for v in (best - lo_step, best + hi_step) if low <= v <= high]


class Tuner:
    """One simulation per scenario (libsumo allows one per process), every grid point on it."""

    def __init__(self, args, scenario: str, bar):
        from merge_scenario import get_scenario

        try:
            self.cfg = get_scenario(scenario, **({} if args.horizon is None else {"horizon": args.horizon}))
        except ValueError as e:
            raise CommandError(str(e)) from None
        self.args, self.bar = args, bar
        self.seeds = [args.seed + i for i in range(args.episodes)]
        self.sim = None

    def idm(self) -> dict:
        """IDM on the same seeds (before this tuner's own simulation: run_idm starts its own)."""
        from merge_scenario import run_idm

        res = report.episodes_result(self.cfg.name, "idm", self.cfg.to_dict(), run_idm(self.cfg, self.seeds))
        self.bar.update(len(self.seeds))
        return res

    def evaluate(self, spec) -> dict:
        from fleet_control.classical import RuleController, road_of
        from fleet_control.comms import CommConfig
        from fleet_control.decentralised import run_episode
        from merge_scenario import MergeSimulation

        if self.sim is None:
            self.sim = MergeSimulation(self.cfg)
        driver = RuleController(spec, road_of(self.sim))
        eps = []
        for e, seed in enumerate(self.seeds):
            eps.append(run_episode(self.sim, driver, pool=self.args.pool, comm=CommConfig(), seed=seed, episode=e))
            self.bar.update(1)
        return report.episodes_result(self.cfg.name, spec.kind, self.cfg.to_dict(), eps, policy_hash=spec.policy_hash)

    def close(self) -> None:
        if self.sim is not None:
            self.sim.close()


def _point(spec, res: dict, idm: dict, objective: str) -> dict:
    return {"spec": spec.describe(), "policy_hash": spec.policy_hash, "params": dict(spec.params),
            "score": score(res, idm, objective), **{k: res[k] for k in FIGURES},
            "ci95": {k: res["ci95"][k] for k in FIGURES}, "collisions": res["collisions"]}


def best_point(points: list[dict]) -> dict:
    """The highest score; of equal scores the point evaluated first (the grid's before a refinement's)."""
    return max(enumerate(points), key=lambda ip: (ip[1]["score"], -ip[0]))[1]


def tune_one(tuner: Tuner, kind: str, grid: Grid, idm: dict, refine: bool) -> list[dict]:
    """Every point evaluated for one controller on one scenario, in the order evaluated."""
    from fleet_control.classical import KINDS, ControllerSpec

    points: dict[tuple, dict] = {}

    def try_point(value: float, variant: dict) -> None:
        spec = ControllerSpec.build(kind, {grid.main: value, **variant})
        key = tuple(spec.params.values())
        if key not in points:
            tuner.bar.set_postfix_str(f"{tuner.cfg.name} {kind} {grid.main}={value:g}")
            points[key] = _point(spec, tuner.evaluate(spec), idm, tuner.args.objective)

    for variant in grid.variants:
        for value in grid.values:
            try_point(value, variant)
    if refine:
        best = best_point(list(points.values()))
        variant = {k: v for k, v in best["params"].items() if any(k in g for g in grid.variants)}
        p = KINDS[kind][0][grid.main]
        values = refinements(grid, best["params"][grid.main], p.low, p.high)
        tuner.bar.total -= (REFINEMENTS - len(values)) * len(tuner.seeds)  # fewer at a bound
        for value in values:
            try_point(value, variant)
    return list(points.values())


def spec_file_name(scenario: str, kind: str) -> str:
    return f"{scenario}_{kind.replace('-', '_')}.toml"


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from fleet_control.classical import ControllerSpec

    scenarios = _list(args.scenarios, _scenario_names(), "scenarios")
    kinds = _list(args.controllers, GRIDS, "controllers")
    grids = dict(GRIDS)
    if args.values is not None:
        if len(kinds) != 1:
            raise CommandError("--values needs exactly one controller (--controllers)")
        grids[kinds[0]] = grids[kinds[0]]._replace(values=_values(args.values))
        try:  # refused before any run
            for v in grids[kinds[0]].values:
                ControllerSpec.build(kinds[0], {grids[kinds[0]].main: v})
        except ValueError as e:
            raise CommandError(f"--values: {e}") from None
    fleet_options.check_seeds(args)
    out = fleet_options.output_dir(args.out, "--out")
    fleet_options.json_path(args.json)
    command = "avfleet " + " ".join(shlex.quote(a) for a in sys.argv[1:])

    per_scenario = sum(len(grids[k].values) * len(grids[k].variants) + (0 if args.no_refine else REFINEMENTS)
                       for k in kinds)
    total = len(scenarios) * (1 + per_scenario) * args.episodes
    results: dict = {"seed": args.seed, "episodes": args.episodes, "objective": args.objective,
                     "horizon": args.horizon, "command": command, "scenarios": {}}
    with tqdm(total=total, unit="episode", desc="tune", disable=args.no_progress, file=sys.stderr) as bar:
        for scen in scenarios:
            tuner = Tuner(args, scen, bar)
            try:
                bar.set_postfix_str(f"{scen} IDM")
                idm = tuner.idm()
                results["scenarios"][scen] = {"idm": {k: idm[k] for k in FIGURES}, "controllers": {}}
                for kind in kinds:
                    points = tune_one(tuner, kind, grids[kind], idm, not args.no_refine)
                    best = best_point(points)
                    results["scenarios"][scen]["controllers"][kind] = {"best": best, "points": points}
                    _write_spec(out / spec_file_name(scen, kind), kind, scen, best, idm, args, command, len(points))
            finally:
                tuner.close()
            report.write_json(out / "tune.json", results)  # a finished scenario is kept
    if args.json:
        report.write_json(args.json, results)
    _print(results, out)
    return 0


def _scenario_names():
    from merge_scenario import SCENARIOS

    return SCENARIOS


def _write_spec(path: Path, kind: str, scenario: str, best: dict, idm: dict, args, command: str, n: int) -> None:
    from fleet_control.classical import ControllerSpec

    last = args.seed + args.episodes - 1
    tuned = {"scenario": scenario, "seeds": [args.seed, last], "objective": args.objective,
             "score": round(best["score"], 4),
             "outflow_veh_per_hour": round(best["outflow_veh_per_hour"], 2),
             "system_mean_speed": round(best["system_mean_speed"], 3),
             "idm_outflow_veh_per_hour": round(idm["outflow_veh_per_hour"], 2),
             "idm_system_mean_speed": round(idm["system_mean_speed"], 3),
             "points": n, "command": command}
    if args.horizon is not None:
        tuned["horizon"] = args.horizon
    spec = ControllerSpec.build(kind, best["params"], tuned)
    path.write_text(spec.to_toml(f"{kind} tuned by `avfleet tune` on {scenario}, traffic seeds {args.seed}..{last} "
                                 f"(docs/controllers.md)"))


def _print(results: dict, out: Path) -> None:
    rows = []
    for scen, r in results["scenarios"].items():
        idm = r["idm"]
        rows.append((scen, "IDM", "", "", idm["outflow_veh_per_hour"], idm["system_mean_speed"],
                     idm["insertion_backlog"], idm["mean_speed"], ""))
        for kind, c in r["controllers"].items():
            b = c["best"]
            changed = ",".join(f"{k}={v:g}" for k, v in b["params"].items()
                               if k == GRIDS[kind].main or any(k in g for g in GRIDS[kind].variants))
            rows.append((scen, kind, changed, len(c["points"]), b["outflow_veh_per_hour"], b["system_mean_speed"],
                         b["insertion_backlog"], b["mean_speed"], b["score"]))
    print(f"seeds {results['seed']}..{results['seed'] + results['episodes'] - 1}, objective {results['objective']} "
          "(ratio to IDM); the best point of each controller:")
    print(report.format_table(["scenario", "controller", "tuned", "points", "outflow veh/h", "system speed m/s",
                               "backlog", "mean speed m/s", "score"], rows))
    print(f"spec files and tune.json in {out}")
