"""CLI commands of the scenario core: `avfleet scenario ...`, `avfleet baseline`, `avfleet plot timespace|queue`.

Heavy imports (libsumo, matplotlib) happen inside the command functions so `avfleet --help`
stays fast. User errors (bad scenario fields, missing files) raise avfleet.cli.CommandError.
"""

from __future__ import annotations

import argparse
import json
import time
import xml.etree.ElementTree as ET
from pathlib import Path

from fleet_launch import fleet_options
from fleet_launch.commandline import parse_sets


def _group(sub: argparse._SubParsersAction, name: str, help: str) -> argparse._SubParsersAction:
    """The sub-subcommand action of command ``name``, created if no other module made it yet
    (so `avfleet plot` can collect plots from several modules)."""
    parser = sub.choices.get(name)
    if parser is None:
        parser = sub.add_parser(name, help=help)
        inner = parser.add_subparsers(dest=f"{name}_command", metavar="WHAT", required=True)
        return inner
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    raise RuntimeError(f"command {name!r} exists without subcommands")


def register(sub: argparse._SubParsersAction) -> None:
    scen = _group(sub, "scenario", "the merge scenarios: export as SUMO files, show what SUMO builds")
    p = scen.add_parser("export", help="write a SUMO config (net, routes, types) that plain `sumo -c` runs")
    fleet_options.add_scenario(p, episodes=None, seed_help="SUMO seed")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write into")
    p.add_argument("--no-measure", action="store_true",
                   help="skip measuring the speed-mode effect for the README (saves ~2 s)")
    p.set_defaults(func=cmd_export)

    p = scen.add_parser("show", help="print a scenario's parameters and what SUMO built for it")
    fleet_options.add_scenario(p, episodes=None, seed_help="SUMO seed")
    p.add_argument("--json", metavar="PATH", help="also write it as JSON")
    p.set_defaults(func=cmd_show)

    p = sub.add_parser("baseline", help="run the IDM-only baseline (AVs driven by SUMO's IDM)")
    fleet_options.add_scenario(p)
    p.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    p.add_argument("--sumo-output", metavar="DIR",
                   help="write SUMO's summary, tripinfo and fcd outputs of each episode under DIR")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_baseline)

    plot = _group(sub, "plot", "figures")
    p = plot.add_parser("timespace", help="time-space diagram of the merge from fcd files, runs side by side")
    _plot_sources(p, "fcd", "an fcd.xml written with --sumo-output")
    p.set_defaults(func=cmd_timespace)
    p = plot.add_parser("queue", help="vehicles in the network and waiting to enter over time, runs overlaid")
    _plot_sources(p, "summary", "a summary.xml written with --sumo-output")
    p.set_defaults(func=cmd_queue)
    p = plot.add_parser("contexts", help="a run's training episodes by the traffic each ran (a mix's context, "
                                         "drawn arrivals), runs side by side")
    p.add_argument("runs", nargs="+", metavar="RUN", help="a folder written by avfleet train (its config.json "
                                                          "and episodes.csv)")
    p.add_argument("--window", type=fleet_options.bounded_int(1), default=20,
                   help="iterations per point (default 20)")
    p.add_argument("--out", required=True, metavar="PNG")
    p.add_argument("--json", metavar="PATH", help="also write the summary as JSON")
    p.set_defaults(func=cmd_contexts)


def _plot_sources(p: argparse.ArgumentParser, kind: str, file_help: str) -> None:
    """The options of a plot of one or several runs' SUMO outputs."""
    p.add_argument(f"--{kind}", action="append", metavar="FILE", help=f"{file_help} (repeat to compare)")
    p.add_argument("--run", action="append", metavar="DIR",
                     help="an episode folder of --sumo-output, or the --sumo-output folder itself (repeat to "
                          "compare, e.g. IDM and a policy on the same seed)")
    p.add_argument("--label", action="append", metavar="NAME",
                   help="a name for each run, in order: the files given as FILE first, then the --run folders "
                        "(default: the folder names)")
    p.add_argument("--episode", type=int, default=0, help="with --run on a multi-episode folder: which (default 0)")
    p.add_argument("--out", required=True, metavar="PNG")
    p.add_argument("--scenario", default=None,
                   help="scenario of the runs (default: scenario.json beside the first, else merge0)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--title", default=None)
    p.add_argument("--dpi", type=int, default=120, help="resolution of the PNG (default 120)")



# ------------------------------------------------------------------------------------------

def _network_facts(cfg) -> dict:
    from merge_scenario import network

    info = network.network_info(str(network.scenario_files(cfg).net))
    internal = {}  # every merge's two internal lanes, ramp first
    for k in range(1, info.ramps + 1):
        for route in ("ramp", "highway"):
            lane = info.internal_lane(route, k)
            internal[f"{route} {lane}"] = info.lane_speed[lane]
    return {
        "sumo": network.sumo_version(),
        "network_length_m": info.total_length,
        "observation_length_m": info.feature_length,
        "merge_priority": info.merge_priority,
        "link_state": info.link_state,
        "internal_lane_speed_m_s": internal,
        "lane_length_m": info.lane_length,
        "highway_route_length_m": info.highway_route_length,
        "ramp_route_length_m": info.ramp_route_length,
    }


def cmd_show(args: argparse.Namespace) -> int:
    from fleet_contract import report

    cfg = fleet_options.scenario_config(args)
    facts = _network_facts(cfg)
    drawn = cfg.for_episode(cfg.seed)  # with sampled fields: the episode of --seed
    derived = {"av_inflow_veh_h": drawn.av_inflow, "human_highway_inflow_veh_h": drawn.human_highway_inflow,
               "control_dt_s": cfg.control_dt, "episode_s": cfg.episode_seconds}
    if cfg.sampled_fields:
        derived = {"scenario_draw": cfg.draw(cfg.seed), **derived}
    print(f"scenario {cfg.name}")
    if cfg.sampled_fields:
        print(f"drawn per episode from its seed: {', '.join(cfg.sampled_fields)}; the derived inflows are "
              f"seed {cfg.seed}'s")
    print(report.format_table(["field", "value"], [(k, v) for k, v in cfg.to_dict().items()]
                              + [(k, v) for k, v in derived.items()]))
    print()
    length = f"L = {facts['network_length_m']:.2f} m"
    if facts["observation_length_m"] != facts["network_length_m"]:  # several merges
        length = (f"{facts['network_length_m']:.2f} m of lanes (the observations' L: "
                  f"{facts['observation_length_m']:.2f} m, Flow's single merge)")
    print(f"SUMO {facts['sumo']} built: {length}, right of way at the "
          f"merge: {facts['merge_priority']} (links {facts['link_state']})")
    for lane, v in facts["internal_lane_speed_m_s"].items():
        print(f"  internal lane {lane}: speed {v:.2f} m/s")
    print(report.format_table(["lane", "length m"], sorted(facts["lane_length_m"].items())))
    if args.json:
        report.write_json(args.json, {"config": cfg.to_dict(), "derived": derived, "network": facts})
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from merge_scenario.export import export_scenario

    cfg = fleet_options.scenario_config(args)
    out = Path(args.out)
    files = export_scenario(cfg, out, measure=not args.no_measure)
    print(f"wrote {files.sumocfg} (+ .net.xml, .rou.xml, .add.xml, README.md)")
    if cfg.sampled_fields:
        print(f"the sampled fields as drawn for seed {cfg.seed}: {cfg.draw(cfg.seed)}")
    print(f"run it: sumo -c {files.sumocfg}    or    sumo-gui -c {files.sumocfg}")
    print("note: the benchmark's speed mode is set through libsumo and is not in these files; see README.md")
    return 0


def cmd_baseline(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from fleet_contract import report
    from merge_scenario import run_idm

    cfg = fleet_options.scenario_config(args)
    fleet_options.json_path(args.json)
    seeds = [cfg.seed + i for i in range(args.episodes)]
    out_root = fleet_options.output_dir(args.sumo_output, "--sumo-output")

    t0 = time.perf_counter()
    with tqdm(total=args.episodes * cfg.horizon, unit="step", desc=f"baseline {cfg.name}",
              disable=args.no_progress, leave=False) as bar:
        episodes = run_idm(cfg, seeds, sumo_output=out_root, progress=bar)

    result = report.episodes_result(cfg.name, "idm", cfg.to_dict(), episodes, wall_s=time.perf_counter() - t0)
    print(f"IDM baseline, {cfg.name}, {args.episodes} episode(s) of {cfg.horizon} steps "
          f"({result['wall_s']:.1f} s)")
    print(report.episode_table(episodes))
    print(report.ci_line(result))
    if out_root is not None:
        report.write_json(out_root / "baseline.json", result)
        print(f"SUMO outputs under {out_root}/ (summary.xml, tripinfo.xml, fcd.xml per episode)")
    if args.json:
        report.write_json(args.json, result)
    return 0


def _plot_inputs(args: argparse.Namespace, kind: str, filename: str):
    """[(label, file)] and the scenario of the runs a plot command names."""
    from fleet_launch.commandline import CommandError
    from merge_scenario import outputs
    from merge_scenario.config import ScenarioConfig, ScenarioError, get_scenario

    files = []
    for path in getattr(args, kind) or []:
        files.append(Path(path))
    for run in args.run or []:
        run = Path(run)
        f = run / filename
        if not f.exists():
            episodes = sorted(run.glob("episode_*"))
            if args.episode >= len(episodes):
                raise CommandError(f"{run}: no {filename} and no episode {args.episode} folder")
            f = episodes[args.episode] / filename
        files.append(f)
    if not files:
        raise CommandError(f"name the runs to plot with --run or --{kind}")
    for f in files:
        if not f.exists():
            raise CommandError(f"{f}: no such file")
    labels = args.label or []
    if labels and len(labels) != len(files):
        raise CommandError(f"--label given {len(labels)} times for {len(files)} runs")
    names = labels or [f.parent.parent.name if f.parent.name.startswith("episode_") else f.parent.name
                       for f in files]
    meta = files[0].parent / outputs.SCENARIO_FILE
    if args.scenario is None and meta.exists():
        try:
            cfg = ScenarioConfig.from_dict(json.loads(meta.read_text()))
            if args.set:
                cfg = cfg.replace(**parse_sets(args.set))
        except (ScenarioError, ValueError) as e:
            raise CommandError(f"{meta}: {e}") from None
    else:
        try:
            cfg = get_scenario(args.scenario or "merge0", **parse_sets(args.set))
        except ScenarioError as e:
            raise CommandError(str(e)) from None
    return list(zip(names, files)), cfg


def cmd_timespace(args: argparse.Namespace) -> int:
    from fleet_launch.commandline import CommandError
    from merge_scenario import outputs
    from merge_scenario.plot import plot_timespace

    runs, cfg = _plot_inputs(args, "fcd", outputs.FCD_FILE)
    try:
        out = plot_timespace(runs, args.out, cfg, title=args.title, dpi=args.dpi)
    except ValueError as e:
        raise CommandError(str(e)) from None
    print(f"wrote {out}")
    return 0


def cmd_contexts(args: argparse.Namespace) -> int:
    from experiments import contexts
    from fleet_contract import report
    from fleet_launch.commandline import CommandError

    fleet_options.output_dir(str(Path(args.out).absolute().parent), "--out")
    fleet_options.json_path(args.json)
    names = [Path(r).name for r in args.runs]
    if len(set(names)) != len(names):
        raise CommandError(f"RUN: two runs named alike ({', '.join(names)}): the figure tells them by name")
    try:
        runs = {name: contexts.windows(contexts.traffic(Path(r)), args.window) for name, r in zip(names, args.runs)}
    except (contexts.ContextsError, ValueError) as e:  # ValueError: a config.json or a figure that is no number
        raise CommandError(f"{e}") from None
    rows = contexts.summary(runs)
    print(f"{'run':>28}  {'traffic':>22}  {'episodes':>8}  outflow veh/h first -> last  system speed m/s first -> last")
    for r in rows:
        print(f"{r['run']:>28}  {r['traffic']:>22}  {r['episodes']:>8}  "
              f"{r['first']['outflow_veh_per_hour']:>13.0f} -> {r['last']['outflow_veh_per_hour']:<6.0f}"
              f"  {r['first']['system_mean_speed']:>16.2f} -> {r['last']['system_mean_speed']:.2f}")
    Path(args.out).write_bytes(contexts.plot(runs, args.window))
    if args.json:
        report.write_json(args.json, {"window": args.window, "runs": rows})
    print(f"wrote {args.out}")
    return 0


def cmd_queue(args: argparse.Namespace) -> int:
    from fleet_launch.commandline import CommandError
    from merge_scenario import outputs
    from merge_scenario.plot import plot_queue

    runs, cfg = _plot_inputs(args, "summary", outputs.SUMMARY_FILE)
    try:
        out = plot_queue(runs, args.out, cfg, title=args.title, dpi=args.dpi)
    except (ValueError, ET.ParseError) as e:
        raise CommandError(f"{e}") from None
    print(f"wrote {out}")
    return 0
