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


class Stranger:
    """A stranger on a fleet's domain and namespace: a node (``node``, spun by ``executor``) and a
    second node on a participant of its own (``flood_node``), so that its oversized messages do not
    share the first one's shared-memory segment and delay the forgeries counted exactly."""

    def __init__(self, name: str, namespace: str):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.context, self.flood_context = rosenv.init(), rosenv.init()
        self.node = rclpy.create_node(name, namespace=namespace, context=self.context)
        self.flood_node = rclpy.create_node(f"{name}_flood", namespace=namespace, context=self.flood_context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.flood_node.destroy_node()
        self.context.try_shutdown()
        self.flood_context.try_shutdown()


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
