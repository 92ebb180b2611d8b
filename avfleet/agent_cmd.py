"""`avfleet agent`: controller nodes for one or more vehicle slots, in this process.

    avfleet agent --slot 3 --pool 20            # one node (what `avfleet run` starts per slot)
    avfleet agent --slot 0-19 --pool 20         # twenty nodes on one executor (threads mode)
    avfleet agent --slot 3 --controller follower-stopper:v_des=12 --scenario merge2   # a rule-based controller

Runs until interrupted (Ctrl-C / SIGINT / SIGTERM), then shuts down cleanly.
"""

from __future__ import annotations

import argparse

from fleet_contract import rosenv, topics
from fleet_launch import drivers, fleet_options, process_options, processes


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("agent", help="run controller node(s) for vehicle slot(s)")
    process_options.add_agent_arguments(p)
    p.set_defaults(func=run)


def _merged(a: dict[str, int], b: dict[str, int]) -> dict[str, int]:
    return {k: a.get(k, 0) + b.get(k, 0) for k in sorted(a.keys() | b.keys())}


def run(args: argparse.Namespace) -> int:
    import rclpy
    import torch
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental.events_executor import EventsExecutor

    from av_agent_node.node import BridgeWatch, ControllerNode, Neighbourhood, spin
    from fleet_control.message_bounds import scenario_bounds
    from fleet_launch.commandline import CommandError

    processes.batch_scheduling()  # before rclpy starts its threads, so they inherit it
    # Many controller processes share two cores: one intra-op thread each.
    torch.set_num_threads(1)
    fleet_options.apply_domain_id(args)
    if max(args.slot) >= args.pool:
        raise CommandError(f"slot {max(args.slot)} is outside a pool of {args.pool}")
    comm = fleet_options.comm_config(args)
    keys = fleet_options.fleet_keys(args)
    source = drivers.driver_source(args)
    loader = drivers.DriverLoader(fleet_options.scenario_config(args))
    policy = loader.load(source)
    drivers.refuse_unheard(args, policy)

    context = rosenv.init(log_dir=args.log_dir, peers=args.peers)
    executor = EventsExecutor(context=context)
    rosenv.defer_stop_signals()
    namespace = args.namespace or "/"
    bounds = scenario_bounds(fleet_options.scenario_config(args), args.pool)
    hub = Neighbourhood(namespace, context, executor, args.slot, args.pool, keys, bounds)
    nodes, controllers = [], []
    for slot in args.slot:
        node = rclpy.create_node(f"av_controller_{slot}", namespace=namespace, context=context,
                                 parameter_overrides=topics.sim_time(), cli_args=topics.sim_time_args())
        controllers.append(ControllerNode(node, executor, slot, args.pool, policy, comm, keys, args.gather_timeout,
                                          policy_path=source, loader=loader, hub=hub, rejoin=args.rejoin))
        executor.add_node(node)
        nodes.append(node)
    if args.roadside:
        hub.hear_roadside(nodes[0])
    nodes[0].get_logger().info(
        f"controlling slot(s) {args.slot} with {source} ({policy.arch} {policy.policy_hash}); comms: {comm.describe()}")
    code = 0
    try:
        def heard():
            times = [t for t in [hub.heard_bridge, *(c.heard_bridge for c in controllers)] if t is not None]
            return max(times, default=None)

        if not spin(executor, controllers, context, BridgeWatch(nodes[0], args.bridge_gone_timeout, heard)):
            code = 3
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for c in controllers:
            c.release()
        if args.stats:
            from fleet_contract.report import write_json

            # What the process's Neighbourhood dropped and the roadside views it heard are counted
            # once, on its first slot.
            first = hub.dropped()
            stats = {str(c.slot): {"offered": c.link_totals.offered, "delivered": c.link_totals.delivered,
                                   "gather_timeouts": c.gather_timeouts,
                                   "dropped": _merged(c.dropped(), first if i == 0 else {})}
                     for i, c in enumerate(controllers)}
            if hub.roadside is not None:
                for c in controllers:
                    stats[str(c.slot)]["roadside_missed"] = c.roadside_missed
                view = hub.roadside.view
                stats[str(controllers[0].slot)].update(
                    roadside_accepted=hub.roadside.accepted, roadside_vehicles=hub.roadside.vehicles,
                    roadside_view=None if view is None else {**view._asdict(),
                                                             "vehicles": [v._asdict() for v in view.vehicles]})
            write_json(args.stats, stats)
        executor.shutdown()
        for node in [*nodes, hub.listen.node]:
            node.destroy_node()
        context.try_shutdown()
    return code
