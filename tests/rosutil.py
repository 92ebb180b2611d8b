"""Helpers for tests that run rclpy in the pytest process itself."""

from __future__ import annotations

import contextlib
import time

from fleet_contract import rosenv


@contextlib.contextmanager
def ros_node(name: str):
    """An rclpy node on its own context and executor, shut down on exit."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    context = rosenv.init()
    node = rclpy.create_node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        yield node, executor
    finally:
        executor.shutdown()
        node.destroy_node()
        context.try_shutdown()


def signed(keys, msg):
    """``msg`` with the MAC its real sender would give it (a command: its slot's key)."""
    from fleet_contract import auth

    kind = type(msg).__name__
    if kind == "AccelCmd":
        msg.mac = auth.mac(keys.slot(msg.slot), auth.command_bytes(msg))
    elif kind == "Observation":
        msg.mac = auth.mac(keys.bridge, auth.observation_bytes(msg))
    elif kind == "FleetRoster":
        msg.mac = auth.mac(keys.bridge, auth.roster_bytes(msg))
    else:
        raise TypeError(kind)
    return msg


def spin_until(executor, predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        executor.spin_once(timeout_sec=0.05)
