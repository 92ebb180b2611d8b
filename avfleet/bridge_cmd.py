"""`avfleet bridge`: the SUMO bridge as a process of its own (started by `avfleet run`, or by hand).

    avfleet bridge --scenario merge2 --pool 20 --episodes 1 --seed 0 --out runs/fleet

Waits for the controllers of every slot to be discovered, runs the episodes, and writes
``<out>/bridge.json`` with each episode's metrics and the fleet counters.
"""

from __future__ import annotations

import argparse
import sys
import time

from fleet_contract import report, rosenv, topics
from fleet_launch import fleet_options, process_options, processes


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bridge", help="run the SUMO bridge node (the fleet's simulation side)")
    process_options.add_bridge_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException

    # The C++ events executor: far less Python work per message than SingleThreadedExecutor.
    from rclpy.experimental.events_executor import EventsExecutor

    from fleet_launch.commandline import CommandError
    from merge_scenario import MergeSimulation
    from sumo_bridge_node.node import Bridge, BridgeOptions, FleetNotReady
    from sumo_bridge_node.supervision import LauncherGone, Supervision

    processes.batch_scheduling()  # before rclpy starts its threads, so they inherit it
    out = fleet_options.output_dir(args.out, "--out")
    fleet_options.json_path(args.json)
    fleet_options.apply_domain_id(args)
    cfg = fleet_options.scenario_config(args)
    try:
        options = BridgeOptions(pool=args.pool, sync=args.sync, deadline_s=args.deadline,
                                real_time_factor=args.real_time_factor,
                                ready_timeout_s=args.ready_timeout, wait_for_agents=not args.no_wait,
                                allow_partial=args.allow_partial)
    except ValueError as e:
        raise CommandError(str(e)) from None
    sumo_output = fleet_options.output_dir(args.sumo_output, "--sumo-output")
    record = fleet_options.record_dir(args.record)
    roadside_range = fleet_options.roadside_range(args)
    keys = fleet_options.fleet_keys(args)

    context = rosenv.init(log_dir=out / "ros_log", peers=args.peers)
    node = rclpy.create_node("sumo_bridge", namespace=args.namespace or "/", context=context,
                             parameter_overrides=topics.sim_time(), cli_args=topics.sim_time_args())
    executor = EventsExecutor(context=context)
    rosenv.defer_stop_signals()
    executor.add_node(node)
    sim = MergeSimulation(cfg, sumo_output=sumo_output)
    bridge = Bridge(node, executor, sim, options, keys, Supervision(sys.stdin.fileno()) if args.supervised else None)
    roadside = None
    if roadside_range is not None:
        from roadside_node.node import RoadsideNode

        roadside = RoadsideNode(context, node.get_namespace(), sim, keys, roadside_range)
        executor.add_node(roadside.node)
        bridge.step_publishers.append(roadside.publish)
    recorder = None
    if record is not None:
        from sumo_bridge_node.recorder import Recorder

        recorder = Recorder(context, node.get_namespace(), options.pool, record, roadside=roadside is not None)
        executor.add_node(recorder.node)
    episodes = []
    results = {}
    try:
        ready_s = bridge.wait_for_fleet()
        if roadside is not None and options.wait_for_agents and not roadside.wait_for_readers(
                executor, options.ready_timeout_s):
            node.get_logger().warning("the roadside view has no reader in some controller process; starting anyway")
        node.get_logger().info(f"fleet ready after {ready_s:.2f} s; running {args.episodes} episode(s)")
        t0 = time.perf_counter()

        def progress(episode):
            return (lambda step: print(f"progress {episode} {step}", flush=True)) if args.progress else None

        for e in range(args.episodes):
            episodes.append(bridge.run_episode(e, args.seed + e, on_step=progress(e)))
        results = {
            "scenario": cfg.name,
            "namespace": node.get_namespace(),
            "sync": options.sync,
            "pool": options.pool,
            "fleet_ready_s": ready_s,
            "wall_s": time.perf_counter() - t0,
            "episodes": episodes,
            **bridge.fleet_counters(),
            "swaps": bridge.swaps,
            "step_timing": bridge.step_timing,
            "roadside": roadside.counters() if roadside is not None else None,
        }
        if recorder is not None:
            views = {} if roadside is None else {topics.ROADSIDE: roadside.views}
            recorder.drain(executor, {**bridge.traffic, **views})
    except (KeyboardInterrupt, ExternalShutdownException):
        print("bridge: interrupted", file=sys.stderr)
        return 130
    except FleetNotReady as e:
        print(f"bridge: error: {e}", file=sys.stderr)
        return 2
    except LauncherGone:
        print("bridge: the launcher is gone; stopping", file=sys.stderr)
        return 1
    finally:
        if recorder is not None:
            counts = recorder.close({"scenario": cfg.to_dict(), "namespace": node.get_namespace(), "pool": options.pool,
                                     "sync": options.sync, "episodes": [{"episode": e["episode"], "seed": e["seed"]}
                                                                        for e in episodes],
                                     "swaps": bridge.swaps})
            if results:
                results["record"] = {"path": str(record), "messages": sum(counts.values())}
        sim.close()
        bridge.close()
        executor.shutdown()
        if roadside is not None:
            roadside.close()
        node.destroy_node()
        context.try_shutdown()
    report.write_json(out / "bridge.json", results)
    if args.json:
        report.write_json(args.json, results)
    if not args.progress:
        for ep in episodes:
            print(f"episode {ep['episode']} (seed {ep['seed']}): outflow {ep['outflow_veh_per_hour']:.0f} veh/h, "
                  f"system speed {ep['system_mean_speed']:.2f} m/s, backlog {ep['insertion_backlog']}, "
                  f"mean speed {ep['mean_speed']:.2f} m/s, return {ep['return']:.1f}, "
                  f"commands applied {ep['commands_applied']}, missing {ep['commands_missing']}")
        print(f"bridge: results in {out / 'bridge.json'}")
    return 0
