"""``avfleet doctor``: is this machine ready to run the fleet?

Prints the versions of Python, rclpy, the RMW, SUMO and torch, the discovery settings in force,
and measures a real round trip of an av_msgs message to a separate echo process over ROS.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import platform
import statistics
import subprocess
import time
import uuid

from fleet_contract import report, rosenv
from fleet_launch import processes


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("doctor", help="check the installation and a ROS round trip")
    p.add_argument("--pings", type=int, default=20, help="round trips to time (default 20)")
    p.add_argument("--timeout", type=float, default=20.0, help="seconds to wait for the echo process")
    p.add_argument("--json", metavar="PATH", help="also write the report as JSON")
    p.set_defaults(func=run)


def _version(dist: str) -> str:
    return importlib.metadata.version(dist)


def _sumo_version() -> str:
    import libsumo  # noqa: F401  (proves the binding loads)

    return _version("eclipse-sumo") + " (libsumo " + _version("libsumo") + ")"


def _torch_version() -> str:
    import torch

    return torch.__version__


def _av_msgs() -> str:
    from av_msgs.msg import AccelCmd, FleetRoster, Observation, RosterEntry  # noqa: F401
    from av_msgs.srv import LoadPolicy  # noqa: F401

    return "Observation, AccelCmd, RosterEntry, FleetRoster, LoadPolicy"


CHECKS = [
    ("python", platform.python_version),
    ("rclpy", lambda: _version("ros-jazzy-rclpy")),
    ("rmw", lambda: rosenv.RMW + " " + _version("ros-jazzy-rmw-fastrtps-cpp")),
    ("sumo", _sumo_version),
    ("torch", _torch_version),
    ("av_msgs", _av_msgs),
]


def round_trip(pings: int, timeout_s: float) -> tuple[list[float], list[str]]:
    """Latencies (ms) of Observation messages echoed by a separate process, and the addresses the
    UDP sockets of both live processes are bound to."""
    import rclpy
    from av_msgs.msg import Observation

    from avfleet.ros_echo import echo_qos

    prefix = f"/avfleet/doctor_{uuid.uuid4().hex[:8]}"
    echo = processes.start_python(
        "avfleet.ros_echo", ["--prefix", prefix], env=rosenv.child_env(),
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    context = rosenv.init()
    node = rclpy.create_node("avfleet_doctor", context=context)
    try:
        received: dict[int, float] = {}
        pub = node.create_publisher(Observation, f"{prefix}/in/Observation", echo_qos())
        node.create_subscription(
            Observation, f"{prefix}/out/Observation",
            lambda m: received.setdefault(m.step, time.perf_counter()), echo_qos(),
        )
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)

        deadline = time.monotonic() + timeout_s
        # Discovery: wait until the echo process's subscriber and publisher are matched.
        while pub.get_subscription_count() == 0 or node.count_publishers(f"{prefix}/out/Observation") == 0:
            if echo.poll() is not None:
                raise RuntimeError(f"echo process exited: {echo.stderr.read().decode()[-500:]}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"no ROS peer discovered within {timeout_s:.0f} s")
            executor.spin_once(timeout_sec=0.05)

        latencies = []
        step = 0
        # The first echo also pays for the last stage of endpoint matching: not counted.
        while len(latencies) < pings + 1:
            if time.monotonic() > deadline:
                raise RuntimeError(f"only {len(latencies)}/{pings} echoes within {timeout_s:.0f} s")
            step += 1
            msg = Observation(step=step, vehicle_id="doctor", features=[0.0] * 5)
            sent = time.perf_counter()
            pub.publish(msg)
            ping_deadline = time.monotonic() + 1.0
            while step not in received and time.monotonic() < ping_deadline:
                executor.spin_once(timeout_sec=0.01)
            if step in received:
                latencies.append((received[step] - sent) * 1e3)
        bound = {rosenv.dotted(a) for pid in (os.getpid(), echo.pid) for a, _ in rosenv.udp_sockets(pid)}
        executor.shutdown()
        return latencies[1:], sorted(bound)
    finally:
        node.destroy_node()
        context.try_shutdown()
        processes.stop(echo)


def run(args: argparse.Namespace) -> int:
    results: dict[str, object] = {}
    failures = []
    print("avfleet doctor")
    for name, check in CHECKS:
        try:
            value = check()
            print(f"  {name:<10} {value}")
            results[name] = value
        except Exception as e:  # every missing piece is reported, not just the first
            print(f"  {name:<10} MISSING: {type(e).__name__}: {e}")
            failures.append(name)

    try:
        settings = rosenv.prepare()
        print(f"  {'discovery':<10} {settings.discovery}")
        print(f"  {'':<10} ROS_AUTOMATIC_DISCOVERY_RANGE={settings.discovery_range}, "
              f"ROS_DOMAIN_ID={settings.domain_id}")
        print(f"  {'ros logs':<10} {settings.log_dir}")
        results["discovery"] = {
            "description": settings.discovery,
            "range": settings.discovery_range,
            "profile": settings.profile,
            "domain_id": settings.domain_id,
        }
    except rosenv.RosEnvError as e:
        print(f"  {'discovery':<10} INVALID: {e}")
        failures.append("discovery")

    if not {"rclpy", "av_msgs", "discovery"} & set(failures):
        try:
            lat, bound = round_trip(args.pings, args.timeout)
            p50 = statistics.median(lat)
            print(f"  {'round trip':<10} {len(lat)} av_msgs/Observation echoes via a second process: "
                  f"p50 {p50:.2f} ms, max {max(lat):.2f} ms")
            results["round_trip_ms"] = {"p50": p50, "max": max(lat), "n": len(lat)}
            results["bound_addresses"] = bound
            # avfleet's own settings and a LOCALHOST or OFF request promise loopback; a user's own
            # profile with the system's range may be a network one (several hosts).
            loopback_expected = (settings.profile in (None, str(rosenv.PROFILE_PATH))
                                 or settings.discovery_range in ("LOCALHOST", "OFF"))
            outside = [a for a in bound if a != "127.0.0.1"]
            if outside and loopback_expected:
                print(f"  {'sockets':<10} NOT LOOPBACK: bound to {', '.join(bound)}")
                failures.append("sockets")
            else:
                print(f"  {'sockets':<10} UDP sockets of both processes bound to {', '.join(bound)}")
        except Exception as e:
            print(f"  {'round trip':<10} FAILED: {e}")
            failures.append("round_trip")

    results["ok"] = not failures
    if args.json:
        report.write_json(args.json, results)
    if failures:
        print(f"doctor: NOT ready, failing: {', '.join(failures)}")
        return 1
    print("doctor: ready")
    return 0
