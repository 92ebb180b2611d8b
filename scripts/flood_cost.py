#!/usr/bin/env python
"""What a flood costs a receiver: CPU per forged message, by kind and size, on the fleet's receive path.

    .venv/bin/python scripts/flood_cost.py [--count 200] [--pool 20]

For each kind, ``--count`` messages are published onto a reader with the fleet's reader QoS
(``topics.reader()``) that is not on any executor, as a switched-off listening node's are; once
they all wait there, the reader is drained as ``SwitchedNode.drain`` does (a raw take, then the
subscription's callback: the size bound, deserialization, the field bounds and the MAC, as
``fleet_contract.bounds.bounded``, ``av_agent_node.node.refusal`` and ``CommandGate`` check them).
The table gives the drain's CPU time per message. Loopback only (``rosenv.init``), on
ROS_DOMAIN_ID 79 unless the environment names another.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time


def kinds(m, keys, b):
    """name -> (message type, topic, messages to send, the receive path's callback on a raw message)."""
    from av_agent_node.node import refusal
    from fleet_contract import auth
    from fleet_contract.bounds import Bounds, bounded
    from sumo_bridge_node.inbox import CommandGate

    def signed(msg, encode, key):
        msg.mac = auth.mac(key, encode(msg))
        return msg

    def roster_check(r):
        return b.roster(r) and auth.verify(keys.bridge, auth.roster_bytes(r), r.mac)

    names = ["f"] * b.features
    obs = dict(episode=1, step=5, vehicle_id="rl_highway.12", slot=3, edge_id="inflow_highway",
               features=[0.5] * b.features, feature_names=names)
    full_roster = dict(episode=1, step=5, entries=[m.RosterEntry(slot=s, vehicle_id=f"rl_highway.{s}")
                                                   for s in range(b.pool)],
                       unbound_vehicle_ids=[f"human_ramp.{i}" for i in range(b.vehicles - b.pool)])
    cmd = dict(episode=1, step=5, vehicle_id="rl_highway.12", slot=3, accel=-1.0, policy_hash="0" * 16, seq=2**62)
    gate = CommandGate(keys)
    on_obs = lambda msg: refusal(keys, b, 3, msg)  # noqa: E731
    on_cmd = lambda msg: gate.check(3, msg)  # noqa: E731
    count = lambda: None  # noqa: E731
    real_cmd = signed(m.AccelCmd(**cmd), auth.command_bytes, keys.slot(3))
    return {
        "observation, 240 KB (oversized)": (m.Observation, "av/slot_3/observation",
                                            m.Observation(features=[0.0] * 60_000, mac=b"x" * 32),
                                            bounded(m.Observation, b.observation_bytes(), on_obs, count)),
        "observation, forged": (m.Observation, "av/slot_3/observation", m.Observation(**obs, mac=b"x" * 32),
                                bounded(m.Observation, b.observation_bytes(), on_obs, count)),
        "observation, replayed": (m.Observation, "av/slot_3/observation",
                                  signed(m.Observation(**obs), auth.observation_bytes, keys.bridge),
                                  bounded(m.Observation, b.observation_bytes(), on_obs, count)),
        "roster, 20,000 entries (oversized)": (m.FleetRoster, "fleet/roster", m.FleetRoster(
            entries=[m.RosterEntry(vehicle_id=f"rl_highway.{i}") for i in range(20_000)]),
            bounded(m.FleetRoster, b.roster_bytes(), roster_check, count)),
        f"roster, forged at the bound ({b.vehicles} vehicles)": (
            m.FleetRoster, "fleet/roster", m.FleetRoster(**full_roster, mac=b"x" * 32),
            bounded(m.FleetRoster, b.roster_bytes(), roster_check, count)),
        "roster, replayed (6 slots bound, 40 vehicles)": (
            m.FleetRoster, "fleet/roster", signed(m.FleetRoster(**(full_roster | dict(
                entries=full_roster["entries"][:6], unbound_vehicle_ids=full_roster["unbound_vehicle_ids"][:34]))),
                auth.roster_bytes, keys.bridge), bounded(m.FleetRoster, b.roster_bytes(), roster_check, count)),
        "command, 64 KB (oversized)": (m.AccelCmd, "av/slot_3/accel_cmd", m.AccelCmd(vehicle_id="v" * 65_536),
                                       bounded(m.AccelCmd, Bounds.command_bytes(), on_cmd, count)),
        "command, forged": (m.AccelCmd, "av/slot_3/accel_cmd", m.AccelCmd(**cmd, mac=b"x" * 32),
                            bounded(m.AccelCmd, Bounds.command_bytes(), on_cmd, count)),
        "command, replayed": (m.AccelCmd, "av/slot_3/accel_cmd", real_cmd,
                              bounded(m.AccelCmd, Bounds.command_bytes(), on_cmd, count)),
    }


def drain_cost(node, msg_type, topic, msg, callback, n: int) -> float:
    """CPU seconds per message of draining ``n`` copies of ``msg`` that wait on a fresh reader."""
    from rclpy.serialization import serialize_message

    from fleet_contract import topics

    pub = node.create_publisher(msg_type, topic + "_cost", topics.reliable())
    sub = node.create_subscription(msg_type, topic + "_cost", callback, topics.reader(), raw=True)
    while pub.get_subscription_count() < 1:
        time.sleep(0.01)
    raw = serialize_message(msg)
    for _ in range(n):
        pub.publish(raw)
        if not _ % topics.DEPTH:  # the writer keeps DEPTH: let the reader take them in as they go
            pub.wait_for_all_acked()
    pub.wait_for_all_acked()
    taken, t0 = 0, time.process_time()
    while (got := sub.handle.take_message(sub.msg_type, sub.raw)) is not None:
        sub.callback(got[0])
        taken += 1
    cost = (time.process_time() - t0) / max(taken, 1)
    node.destroy_subscription(sub)
    node.destroy_publisher(pub)
    if taken != n:
        raise SystemExit(f"{topic}: {taken} of {n} messages waited on the reader")
    return cost


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=200, help="messages per kind (at most topics.READER_DEPTH)")
    ap.add_argument("--pool", type=int, default=20, help="the fleet's slots: the roster's bound")
    args = ap.parse_args()
    os.environ.setdefault("ROS_DOMAIN_ID", "79")
    os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="flood_cost_log_"))
    import av_msgs.msg as m
    import rclpy

    from fleet_contract import auth, rosenv, topics
    from fleet_control.message_bounds import largest_bounds

    if args.count > topics.READER_DEPTH:
        raise SystemExit(f"--count is at most {topics.READER_DEPTH}, the reader's depth")
    context = rosenv.init()
    node = rclpy.create_node("flood_cost", context=context)
    keys, b = auth.FleetKeys(auth.new_key()), largest_bounds(args.pool)
    print(f"reader depth {topics.READER_DEPTH}, {args.count} messages per kind; bounds {b}")
    print(f"{'kind':<48} {'µs per message':>15}")
    try:
        for name, (msg_type, topic, msg, callback) in kinds(m, keys, b).items():
            print(f"{name:<48} {drain_cost(node, msg_type, topic, msg, callback, args.count) * 1e6:>15.1f}")
    finally:
        node.destroy_node()
        context.try_shutdown()


if __name__ == "__main__":
    main()
