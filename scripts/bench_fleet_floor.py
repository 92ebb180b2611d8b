#!/usr/bin/env python
"""What the fleet's ROS traffic alone costs per step: the message pattern, without SUMO or a policy.

Developer tool: a skeleton of the fleet's ROS traffic for profiling its floor, not a part of the product.

    .venv/bin/python scripts/bench_fleet_floor.py [--pool 20[,8]] [--bound 5] [--steps 750] [--repeat 3]

Starts one "bridge" process and `--pool` "controller" processes that exchange exactly the fleet's
lockstep traffic (msgs_schema/README.md): every step the bridge publishes /clock, the roster and
the observations of `--bound` slots; every controller subscribes, like `av_agent_node`, to its own
observation topic on an executor-attached node and to the roster and every other slot's topic on
a second node that is on the executor only while the slot is bound; each bound controller answers
with an AccelCmd as soon as it holds its own observation, the roster and its neighbours'; the
bridge waits for every answer, then publishes the next step. Nothing else runs: no simulation, no
decision, no validation. Same QoS, message types, `SCHED_BATCH` and EventsExecutor as the fleet.

Beside it, in the same run, the per-vehicle in-process episode of `avfleet bench` (merge2 seed 0,
bundled policy, the median of `--repeat`) is the baseline: the script prints the skeleton's time
for `--steps` steps against it. If the skeleton alone is near or above 3x the in-process episode,
a fleet 3x the in-process time cannot be had on this machine with one topic per vehicle.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

FEATURES = [0.4, 0.0, 0.05, 0.0, 0.05]


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def _observation(m, slot: int, step: int, feature_names: list[str]):
    return m.Observation(episode=0, step=step, vehicle_id=f"rl_inflow_highway.{slot}", slot=slot,
                         position=100.0 + 10 * slot, speed=12.0, edge_id="inflow_highway", lane_index=0,
                         features=FEATURES, feature_names=feature_names)


def controller(slot: int, pool: int, bound: int) -> None:
    from fleet_contract import rosenv, topics
    from fleet_launch import processes

    processes.batch_scheduling()
    ctx = rosenv.init()
    import av_msgs.msg as m
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental.events_executor import EventsExecutor

    from av_agent_node.node import listening_node

    ex = EventsExecutor(context=ctx)
    main = rclpy.create_node(f"floor_ctrl_{slot}", context=ctx)
    listen = listening_node(f"floor_ctrl_{slot}_listen", "/", ctx)
    qos = topics.reliable()
    pub = main.create_publisher(m.AccelCmd, topics.accel_cmd(slot), qos)
    heard: dict[int, int] = {}  # step -> messages of that step so far
    need = 2 + (bound - 1)      # own observation, roster, the other bound slots' observations

    cpu = {"first": None, "last": 0.0}  # this process's CPU at its first and its latest message

    def on_msg(msg):
        cpu["last"] = _cpu_s()
        if cpu["first"] is None:
            cpu["first"] = cpu["last"]
        n = heard[msg.step] = heard.get(msg.step, 0) + 1
        if n == need:
            del heard[msg.step]
            pub.publish(m.AccelCmd(episode=0, step=msg.step, vehicle_id=f"rl_inflow_highway.{slot}", slot=slot,
                                   accel=0.1, policy_hash="0123456789abcdef", neighbours_used=bound - 1, seq=msg.step))

    main.create_subscription(m.Observation, topics.observation(slot), on_msg, qos)
    listen.create_subscription(m.FleetRoster, topics.ROSTER, on_msg, qos)
    for s in range(pool):
        if s != slot:
            listen.create_subscription(m.Observation, topics.observation(s), on_msg, qos)
    ex.add_node(main)
    if slot < bound:
        ex.add_node(listen)  # bound for the whole run; the idle ones keep it off, as av_agent_node does
    try:
        while ctx.ok():
            ex.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        used = 0.0 if cpu["first"] is None else cpu["last"] - cpu["first"]
        print(json.dumps({"slot": slot, "cpu_s": used}), flush=True)


def bridge(pool: int, bound: int, steps: int, warmup: int) -> None:
    from fleet_contract import rosenv, topics
    from fleet_launch import processes

    processes.batch_scheduling()
    ctx = rosenv.init()
    import av_msgs.msg as m
    import rclpy
    from builtin_interfaces.msg import Time
    from rclpy.experimental.events_executor import EventsExecutor
    from rosgraph_msgs.msg import Clock

    ex = EventsExecutor(context=ctx)
    from merge_scenario import FEATURE_NAMES

    names = list(FEATURE_NAMES)
    node = rclpy.create_node("floor_bridge", context=ctx)
    ex.add_node(node)
    qos = topics.reliable()
    clock = node.create_publisher(Clock, topics.CLOCK, topics.clock())
    roster = node.create_publisher(m.FleetRoster, topics.ROSTER, qos)
    obs = [node.create_publisher(m.Observation, topics.observation(s), qos) for s in range(pool)]
    answered = {"step": -1, "n": 0}

    def on_cmd(msg):
        if msg.step == answered["step"]:
            answered["n"] += 1

    for s in range(bound):
        node.create_subscription(m.AccelCmd, topics.accel_cmd(s), on_cmd, qos)
    deadline = time.monotonic() + 60
    while (roster.get_subscription_count() < pool or any(p.get_subscription_count() < pool for p in obs)
           or any(node.count_publishers(topics.accel_cmd(s)) < 1 for s in range(bound))):
        if time.monotonic() > deadline:
            raise SystemExit("the floor skeleton's controllers did not all match within 60 s")
        ex.spin_once(timeout_sec=0.05)
    time.sleep(1.0)  # let discovery traffic settle
    entries = [m.RosterEntry(slot=s, vehicle_id=f"rl_inflow_highway.{s}") for s in range(bound)]
    for step in range(warmup + steps):
        if step == warmup:
            t0, c0 = time.perf_counter(), _cpu_s()
        answered["step"], answered["n"] = step, 0
        stamp = Time(sec=step // 2, nanosec=(step % 2) * 500_000_000)
        clock.publish(Clock(clock=stamp))
        roster.publish(m.FleetRoster(episode=0, step=step, stamp=stamp, entries=entries))
        for s in range(bound):
            obs[s].publish(_observation(m, s, step, names))
        while answered["n"] < bound:
            ex.spin_once(timeout_sec=0.5)
    print(json.dumps({"wall_s": time.perf_counter() - t0, "cpu_s": _cpu_s() - c0, "steps": steps}), flush=True)
    ctx.try_shutdown()


def skeleton(pool: int, bound: int, steps: int, domain_id: int) -> dict:
    from fleet_contract import rosenv
    from fleet_launch import processes

    log_dir = tempfile.mkdtemp(prefix="avfleet_floor_")
    env = rosenv.child_env(ROS_DOMAIN_ID=str(domain_id), ROS_LOG_DIR=log_dir)
    me = [sys.executable, str(Path(__file__).resolve())]
    ctrls = [subprocess.Popen(me + ["--role", "controller", "--slot", str(s), "--pool", str(pool), "--bound", str(bound)],
                              env=env, stdout=subprocess.PIPE, text=True) for s in range(pool)]
    try:
        out = subprocess.run(me + ["--role", "bridge", "--pool", str(pool), "--bound", str(bound), "--steps", str(steps)],
                             env=env, stdout=subprocess.PIPE, text=True, check=True, timeout=600).stdout
        res = json.loads(out.strip().splitlines()[-1])
    finally:
        for p in ctrls:
            processes.stop(p)
        rosenv.clean_shm()
    ctrl_cpu = [json.loads(p.stdout.read().strip().splitlines()[-1])["cpu_s"] for p in ctrls if p.stdout]
    res["controllers_cpu_s"] = sum(ctrl_cpu)  # first to last message, warm-up steps included
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pool", default="20,8", help="controller processes; a comma list runs each")
    ap.add_argument("--bound", type=int, default=5, help="bound slots per step (merge2 seed 0: 5.4 on average)")
    ap.add_argument("--steps", type=int, default=750)
    ap.add_argument("--repeat", type=int, default=3, help="in-process episodes for the baseline (median)")
    ap.add_argument("--domain-id", type=int, default=62)
    ap.add_argument("--role", choices=["controller", "bridge"], help=argparse.SUPPRESS)
    ap.add_argument("--slot", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "controller":
        controller(args.slot, int(args.pool), args.bound)
        return 0
    if args.role == "bridge":
        bridge(int(args.pool), args.bound, args.steps, warmup=50)
        return 0

    from benchmarks.sections import Plan, section_eval
    from fleet_launch.fleet_options import DEFAULT_POLICY
    from merge_scenario import get_scenario

    print(f"fleet traffic alone: {args.bound} bound slots, {args.steps} steps, lockstep; baseline: in-process merge2 "
          f"episode (seed 0, {DEFAULT_POLICY.name})")
    for pool in (int(p) for p in args.pool.split(",")):
        ref = section_eval(Plan(args.repeat, 1, 1, None), get_scenario("merge2", seed=0), str(DEFAULT_POLICY),
                           pool)["per_vehicle"]
        res = skeleton(pool, args.bound, args.steps, args.domain_id)
        per_step = res["wall_s"] / res["steps"] * 1e3
        walls = ", ".join(f"{r['wall_s']:.2f}" for r in ref["runs"])
        print(f"pool {pool:>2}: traffic alone {res['wall_s']:.2f} s ({per_step:.2f} ms per step; bridge CPU "
              f"{res['cpu_s'] / res['steps'] * 1e3:.2f} ms/step, controllers' CPU "
              f"{res['controllers_cpu_s'] / res['steps'] * 1e3:.2f} ms/step); in-process episode {ref['wall_s']:.2f} s "
              f"({walls}); traffic alone = {res['wall_s'] / ref['wall_s']:.2f}x "
              f"the in-process episode")
    return 0


if __name__ == "__main__":
    sys.exit(main())
