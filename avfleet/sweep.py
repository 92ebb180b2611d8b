"""`avfleet sweep-loss`: how the fleet degrades as vehicles hear each other worse.

    avfleet sweep-loss --scenario merge2 --policy CKPT --rates 0,0.2,0.5,0.8 --episodes 3 --seed 0 \\
        [--model bernoulli|gilbert-elliott] [--burst 4] [--via ros|inprocess] --out DIR
    avfleet sweep-loss --controller checkpoints/classical/merge2_follower_stopper.toml ...  # a rule-based controller

Every rate runs the same traffic seeds (seed .. seed+episodes-1) and the same communication
seed, so the rates differ only in what is lost. Through the real ROS fleet by default
(`avfleet run`, lockstep), or in-process (`fleet_control.decentralised`, the same decisions without
ROS). Writes ``DIR/results.csv``, ``DIR/results.json`` (per rate: mean and 95% CI of outflow,
system mean speed, end backlog, mean speed and return, and the delivered ratio; Welch's t-test
between every pair of rates) and
``DIR/loss_sweep.png``. Resumable: each finished rate is kept in ``DIR/rates/<rate>.json``, and a
rerun skips it.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import subprocess
import sys
from pathlib import Path

from fleet_contract import report
from fleet_launch import drivers, fleet_options, process_options

# What each rate reports (mean and 95% CI over episodes), the metrics that count the whole demand first.
METRICS = report.COMPARED_KEYS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep-loss", help="sweep the communication loss rate through the fleet")
    fleet_options.add_scenario(p, episodes=3)
    p.add_argument("--policy", default=str(fleet_options.DEFAULT_POLICY), metavar="CKPT")
    drivers.add_controller(p)
    p.add_argument("--rates", default="0,0.2,0.5,0.8", help="comma-separated loss rates in [0, 1]")
    p.add_argument("--model", choices=["bernoulli", "gilbert-elliott"], default="bernoulli")
    p.add_argument("--burst", type=float, default=4.0,
                   help="gilbert-elliott: mean burst length in steps (default 4)")
    p.add_argument("--via", choices=["ros", "inprocess"], default="ros")
    fleet_options.add_fleet(p)
    p.add_argument("--mode", choices=["processes", "threads"], default="processes")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--json", metavar="PATH", help="also write results.json to PATH")
    p.set_defaults(func=run)


def parse_rates(text: str) -> list[float]:
    from fleet_launch.commandline import CommandError

    try:
        rates = [float(r) for r in text.split(",") if r.strip()]
    except ValueError:
        raise CommandError(f"--rates: not a list of numbers: {text!r}") from None
    if not rates or any(not 0 <= r <= 1 for r in rates) or len(set(rates)) != len(rates):
        raise CommandError(f"--rates must be distinct loss rates in [0, 1], got {text!r}")
    return rates


def comm_spec(model: str, rate: float, burst: float) -> str:
    """The --comm spec whose mean loss is ``rate`` (gilbert-elliott: bursts of ``burst`` steps)."""
    if model == "bernoulli":
        return f"model=bernoulli,loss={rate!r}"
    # Good state never loses, bad state always does: mean burst = 1/p_bg, mean loss = pi_bad.
    p_bg = 1.0 / burst
    p_gb = 1.0 if rate == 1 else rate * p_bg / (1.0 - rate)
    if p_gb > 1 + 1e-9:
        raise ValueError(f"a mean loss of {rate} with bursts of {burst} steps needs p_gb > 1; use shorter bursts")
    p_gb = min(p_gb, 1.0)
    p_bg = 0.0 if rate == 1 else p_bg
    return f"model=gilbert-elliott,p_gb={p_gb!r},p_bg={p_bg!r},loss_good=0,loss_bad=1"


def _run_rate_ros(args, rate: float, spec: str, out: Path) -> dict:
    from fleet_launch.commandline import CommandError

    cmd = [sys.executable, "-m", "avfleet.cli", "run",
           *fleet_options.forward(args, process_options.add_run_arguments, exclude=("out", "json", "policy")),
           "--policy", args.policy, "--comm", spec, "--out", str(out)]
    with open(out.parent / f"{out.name}.log", "w") as log:
        code = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL).returncode
    if code != 0:
        log = out.parent / (out.name + ".log")
        raise CommandError(f"the fleet run for loss {rate} failed (exit {code}); see {log}")
    res = json.loads((out / "results.json").read_text())
    return {"episodes": res["episodes"], "delivered_ratio": res["delivered_ratio"], "comm": res["comm"],
            "gather_timeouts": res["gather_timeouts"]}


class _InProcess:
    """One simulation for the whole sweep (libsumo allows one per process)."""

    def __init__(self, args):
        from fleet_control.classical import ControllerSpec, RuleController, road_of
        from fleet_launch.drivers import check_driver
        from merge_scenario import MergeSimulation

        self.sim = MergeSimulation(fleet_options.scenario_config(args))
        driver = check_driver(args)
        self.policy = RuleController(driver, road_of(self.sim)) if isinstance(driver, ControllerSpec) else driver

    def run_rate(self, args, spec: str, on_episode) -> dict:
        from fleet_control.comms import parse_comm
        from fleet_control.decentralised import run_episode

        comm = parse_comm(spec)
        eps = []
        for e in range(args.episodes):
            eps.append(run_episode(self.sim, self.policy, pool=args.pool, comm=comm, seed=args.seed + e, episode=e))
            on_episode()
        offered_ratio = [ep["delivered_ratio"] for ep in eps if ep["delivered_ratio"] is not None]
        return {"episodes": eps, "comm": comm.describe(),
                "delivered_ratio": sum(offered_ratio) / len(offered_ratio) if offered_ratio else None}

    def close(self):
        self.sim.close()


def summarise(rate: float, raw: dict) -> dict:
    row = {"rate": rate, "comm": raw["comm"], "episodes": len(raw["episodes"]),
           "delivered_ratio": raw["delivered_ratio"]}
    for k in METRICS:
        mean, ci = report.mean_ci95([e[k] for e in raw["episodes"]])
        row[k] = mean
        row[f"{k}_ci95"] = ci
    row["collisions"] = sum(e["collisions"] for e in raw["episodes"])
    # through ROS, the AV-steps decided without every neighbour the roster listed (a loaded machine
    # makes them; in-process there are none to count)
    row["gather_timeouts"] = raw.get("gather_timeouts")
    return row


def welch_tests(raws: dict[float, dict]) -> list[dict]:
    from scipy import stats

    tests = []
    for a, b in itertools.combinations(sorted(raws), 2):
        for k in METRICS:
            xa = [e[k] for e in raws[a]["episodes"]]
            xb = [e[k] for e in raws[b]["episodes"]]
            if len(xa) < 2 or len(xb) < 2:
                t, p = float("nan"), float("nan")
            else:
                t, p = stats.ttest_ind(xa, xb, equal_var=False)
            tests.append({"rate_a": a, "rate_b": b, "metric": k, "t": float(t), "p": float(p)})
    return tests


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(METRICS), figsize=(4.2 * len(METRICS), 3.8))
    rates = [r["rate"] for r in rows]
    for ax, k in zip(axes, METRICS):
        ax.errorbar(rates, [r[k] for r in rows], yerr=[r[f"{k}_ci95"] for r in rows], marker="o", capsize=4)
        ax.set_xlabel("loss rate")
        ax.set_ylabel(report.LABELS[k])
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from fleet_launch.commandline import CommandError
    from fleet_launch.drivers import check_driver

    rates = parse_rates(args.rates)
    try:
        specs = {r: comm_spec(args.model, r, args.burst) for r in rates}
    except ValueError as e:
        raise CommandError(str(e)) from None
    policy_hash = check_driver(args).policy_hash  # refuse a bad checkpoint or controller before any run
    out = fleet_options.output_dir(args.out, "--out")
    fleet_options.json_path(args.json)
    (out / "rates").mkdir(parents=True, exist_ok=True)
    settings = {"scenario": args.scenario, "policy_hash": policy_hash, "episodes": args.episodes,
                "seed": args.seed, "horizon": args.horizon, "model": args.model, "burst": args.burst,
                "via": args.via, "pool": args.pool, "mode": args.mode, **({"set": args.set} if args.set else {})}

    raws: dict[float, dict] = {}
    todo = []
    for r in rates:
        f = out / "rates" / f"{r!r}.json"
        if f.exists():
            saved = json.loads(f.read_text())
            if saved["settings"] != settings:
                raise CommandError(f"{f} was made with other settings ({saved['settings']}); use another --out")
            raws[r] = saved
        else:
            todo.append(r)
    if raws:
        print(f"sweep-loss: resuming, {len(raws)} rate(s) already done: {sorted(raws)}")
    inproc = _InProcess(args) if args.via == "inprocess" and todo else None
    try:
        with tqdm(total=len(todo) * args.episodes, unit="episode", desc="sweep-loss", file=sys.stderr) as bar:
            for r in todo:
                bar.set_description(f"loss {r}")
                if inproc is not None:
                    raw = inproc.run_rate(args, specs[r], lambda: bar.update(1))
                else:
                    raw = _run_rate_ros(args, r, specs[r], out / "rates" / f"{r!r}")
                    bar.update(args.episodes)
                raw["settings"] = settings
                report.write_json(out / "rates" / f"{r!r}.json", raw)  # a finished rate is never lost
                raws[r] = raw
    finally:
        if inproc is not None:
            inproc.close()

    rows = [summarise(r, raws[r]) for r in sorted(raws)]
    results = {**settings, "rates": rows, "welch": welch_tests(raws)}
    report.write_json(out / "results.json", results)
    if args.json:
        report.write_json(args.json, results)
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[k for k in rows[0] if k != "comm"])
        w.writeheader()
        for row in rows:
            w.writerow({k: v for k, v in row.items() if k != "comm"})
    plot(rows, out / "loss_sweep.png", f"{args.scenario}, policy {policy_hash}, {args.model} loss, via {args.via}")

    print(report.format_table(
        ["loss", "delivered", *(h for k in METRICS for h in (report.LABELS[k], "±95%")), "collisions"],
        [(r["rate"], "n/a" if r["delivered_ratio"] is None else r["delivered_ratio"],
          *(v for k in METRICS for v in (r[k], r[f"{k}_ci95"])), r["collisions"]) for r in rows]))
    print("Welch's t-test on outflow and system mean speed (p-values):")
    for t in results["welch"]:
        if t["metric"] in ("outflow_veh_per_hour", "system_mean_speed"):
            print(f"  {t['rate_a']} vs {t['rate_b']}, {report.LABELS[t['metric']]}: t = {t['t']:.2f}, p = {t['p']:.3g}")
    print(f"results in {out}: results.csv, results.json, loss_sweep.png")
    return 0
