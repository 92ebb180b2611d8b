"""`avfleet bench [--quick] [--json PATH] [--out docs/BENCHMARKS.md]`: every speed figure of the product.

Measures, on this machine, one section after the other (each speed also as a ratio to its baseline,
measured in the same run):

1. simulation: true libsumo stepping (every AV on IDM, no observations: ``benchmarks.libsumo_episodes``) against the
   IDM baseline through ``MergeSimulation`` (observations read every step, as a policy would);
2. evaluation: ``avfleet eval`` of the bundled policy per vehicle (each AV alone, as the fleet decides)
   and batched (one forward over all AVs), against the IDM baseline;
3. training: PPO iterations of a copy of the periodic default's training run against libsumo in one
   process and in one process per core side by side;
4. the fleet per mode (processes, threads, hybrid) on merge2 in lockstep against the per-vehicle
   evaluation of the same episode: wall time and ratio, parity, control latency p50/p99, fleet ready
   time, memory per controller, CPU per AV-step;
5. scaling: merge2 and its dense presets (2x, 4x, 8x the AVs on the road) through the hybrid fleet:
   AVs on the road, bridge step time, CPU per AV-step, latency and the real-time factor reached.
   Its AVs are driven by the FollowerStopper (``SCALING_DRIVER``): the merge2 policy holds the dense
   presets' AVs back at their entrances (docs/networks.md), so it would not put their AVs on the road.

Asked for by name only (``--sections``), each a module of ``benchmarks``: ``overhead`` (MergeSimulation
against raw SUMO on merge0, merge1 and merge2, and per-call costs), ``fault`` (an episode with a
controller killed against clean ones), ``record`` (episodes with ``--record`` against without),
``swap`` (live policy swaps on a running fleet), ``flood`` (CPU per forged message on the receive
path), ``update`` (an epoch of the PPO update with minibatches of random steps and by width) and
``ray`` (rollouts on a Ray cluster).

Repeated sections report medians. The targets (docs/BENCHMARKS.md) are checked at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from benchmarks import (
    fault_cost,
    flood_cost,
    ray_rollouts,
    record_cost,
    scenario_overhead,
    swap_cost,
    training_copy,
    update_cost,
)
from benchmarks.load_watch import SETTLE_S, LoadWatch
from benchmarks.results import COST_SECTIONS, comparison, headline, kept_notes, machine, markdown, targets
from benchmarks.sections import (
    DEFAULT_OUT,
    REPO,
    TRAINING_RUN,
    Plan,
    section_eval,
    section_fleet,
    section_scaling,
    section_sim,
    section_train,
    shown,
)
from fleet_contract import report
from fleet_launch import fleet_options

DEFAULT_SECTIONS = ("sim", "eval", "train", "fleet", "scaling")
SECTIONS = (*DEFAULT_SECTIONS, "ray", *COST_SECTIONS)
# The second policy of the swap section: the Flow-reward merge2 policy, as docs/fleet.md's swaps.
SWAP_POLICY = REPO / "checkpoints" / "flow" / "merge2_attention_s0"
FLOOD_MESSAGES = 200  # per kind: the readers' depth, a full queue


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="measure every speed figure and write docs/BENCHMARKS.md",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true",
                   help="fewer repeats and shorter dense episodes (under 10 minutes on 2 cores)")
    p.add_argument("--out", default=str(DEFAULT_OUT), metavar="MD",
                   help=f"the report to write (default {DEFAULT_OUT.relative_to(REPO)})")
    p.add_argument("--json", metavar="PATH", help="also write every figure as JSON")
    p.add_argument("--compare", metavar="JSON",
                   help="an earlier run's --json: the report gives every headline figure beside it, as a ratio")
    p.add_argument("--sections", default=",".join(DEFAULT_SECTIONS),
                   help=f"comma list of sections to run (default {','.join(DEFAULT_SECTIONS)}; also "
                        f"{', '.join(SECTIONS[len(DEFAULT_SECTIONS):])})")
    p.add_argument("--policy", default=str(fleet_options.DEFAULT_POLICY), metavar="CKPT",
                   help="the policy of the eval and fleet sections (default the bundled one)")
    p.add_argument("--scenario", default="merge2",
                   help="the scenario of the sim, eval and fleet sections (default merge2; scaling runs merge2 and "
                        "its dense presets)")
    p.add_argument("--pool", type=fleet_options.bounded_int(1, fleet_options.PROCESS_MAX), default=20,
                   help="controller slots of the eval, fleet, fault, record and swap sections, and the roster bound "
                        "of the flood section (default 20, as avfleet run)")
    p.add_argument("--training-run", default=str(TRAINING_RUN), metavar="DIR",
                   help="the training run whose copy the train section times (default the periodic default's, "
                        f"{TRAINING_RUN.relative_to(REPO)})")
    p.add_argument("--swap-policy", default=str(SWAP_POLICY), metavar="CKPT",
                   help="the swap section swaps between --policy and this one (default "
                        f"{SWAP_POLICY.relative_to(REPO)})")
    p.add_argument("--domain-id", type=fleet_options.bounded_int(0, fleet_options.DOMAIN_ID_MAX),
                   help="ROS_DOMAIN_ID of the fleet runs (default: the environment's, else 0)")
    p.add_argument("--settle", type=float, default=SETTLE_S, metavar="SECONDS",
                   help=f"before each section, wait at most this long for the 1-minute load average to fall to the "
                        f"cores' count (default {SETTLE_S:g}; 0: no wait, and a loaded section is flagged as such)")
    p.add_argument("--ray-address", metavar="HOST:PORT",
                   help="the Ray cluster of the ray section (rollouts with 1, 2 and 4 Ray actors; not in the default "
                        "sections)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from fleet_launch.commandline import CommandError
    from merge_scenario import ScenarioError, get_scenario

    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = set(sections) - set(SECTIONS)
    if unknown:
        raise CommandError(f"--sections: unknown {', '.join(sorted(unknown))}; known: {', '.join(SECTIONS)}")
    if "ray" in sections and not args.ray_address:
        raise CommandError("--sections ray: give the cluster with --ray-address HOST:PORT")
    out = Path(args.out)
    if not out.parent.is_dir():
        raise CommandError(f"--out: directory {out.parent} does not exist")
    if args.json:
        fleet_options.json_path(args.json)
    earlier = None
    if args.compare:
        try:
            earlier = json.loads(Path(args.compare).read_text())
            headline(earlier)
            earlier["machine"]["loadavg_start"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise CommandError(f"--compare {args.compare}: not the JSON of an avfleet bench run ({e})") from None
    from fleet_launch.drivers import load_policy

    load_policy(args.policy)  # a bad checkpoint is refused before anything runs
    if "swap" in sections:
        load_policy(args.swap_policy)
    plan = Plan.of(args.quick)
    try:
        cfg = get_scenario(args.scenario, seed=0)
    except ScenarioError as e:
        raise CommandError(str(e)) from None
    run_dir = Path(args.training_run)
    if {"train", "ray", "update"} & set(sections) and not (run_dir / "trainer_state.pt").is_file():
        raise CommandError(f"--training-run: {run_dir} is not a training run folder (no trainer_state.pt)")
    res: dict = {"machine": machine(), "plan": ("quick: " if args.quick else "full: ") + repr(plan),
                 "scenario": cfg.name, "policy": shown(Path(args.policy))}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="avfleet-bench-") as d, \
            tqdm(total=len(sections), unit="section", desc="bench") as bar:
        work = Path(d)
        sections_run = {
            "sim": lambda: section_sim(plan, cfg),
            "eval": lambda: section_eval(plan, cfg, args.policy, args.pool),
            "train": lambda: section_train(plan, run_dir),
            "fleet": lambda: section_fleet(plan, cfg, args.policy, args.pool, work, args.domain_id,
                                           res.get("eval", {}).get("per_vehicle")),
            "scaling": lambda: section_scaling(plan, work, args.domain_id),
            "ray": lambda: ray_rollouts.section_ray(args.ray_address, training_copy.read_run(run_dir),
                                                 2 * plan.repeats, res.get("train", {}).get("train", {}).get(
                                                     "update_s_per_iter")),
            "overhead": lambda: scenario_overhead.section_overhead(plan.overhead_repeats),
            "fault": lambda: fault_cost.section_fault(plan.fleet_repeats, args.pool, work, args.domain_id),
            "record": lambda: record_cost.section_record(plan.fleet_repeats, args.pool, work, args.domain_id),
            "swap": lambda: swap_cost.section_swap(args.policy, args.swap_policy, swap_cost.SWAPS, args.pool, work,
                                            args.domain_id),
            "flood": lambda: flood_cost.section_flood(FLOOD_MESSAGES, args.pool, str(work / "ros_log"), args.domain_id),
            "update": lambda: update_cost.section_update(training_copy.read_run(run_dir), 2 * plan.repeats),
        }
        for name in sections:
            bar.set_postfix_str(name)
            with LoadWatch(settle_s=args.settle) as load:
                res[name] = sections_run[name]()
            res.setdefault("load", {})[name] = load.to_dict()
            bar.update()
    res["wall_s"] = time.perf_counter() - t0
    res["targets"] = targets(res)
    res["loadavg_end"] = os.getloadavg()
    command = " ".join(["avfleet bench", *sys.argv[2:]]) if sys.argv[1:2] == ["bench"] else "avfleet bench"
    compared = comparison(res, earlier, shown(Path(args.compare))) if earlier else []
    out.write_text(markdown(res, command, kept_notes(out), compared))
    print(markdown(res, command, compared=compared))
    print(f"wrote {out} in {res['wall_s']:.0f} s")
    if args.json:
        report.write_json(args.json, res)
    return 0
