"""`avfleet bench --sections flood`: what a flood costs a receiver, CPU per message by kind and size.

For each kind, ``count`` messages are published onto a reader with the fleet's reader QoS
(``topics.reader()``) that is on no executor, as a switched-off listening node's are; once they all
wait there, the reader is drained as ``SwitchedNode.drain`` does (a raw take, then the subscription's
callback: the size bound, deserialization, the field bounds and the MAC, as
``fleet_contract.bounds.bounded``, ``fleet_control.refusals.refusal`` and ``CommandGate`` check them).
The figure is the drain's CPU time per message. rclpy runs in a child process of its own, on
loopback (``rosenv.init``).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time


def kinds(m, keys, b):
    """name -> (message type, topic, the message, the receive path's callback on a raw message)."""
    from fleet_contract import auth
    from fleet_contract.bounds import Bounds, bounded
    from fleet_control.refusals import refusal
    from sumo_bridge_node.inbox import CommandGate

    def signed(msg, encode, key):
        msg.mac = auth.mac(key, encode(msg))
        return msg

    def roster_check(r):
        return b.roster(r) and auth.verify(keys.bridge, auth.roster_bytes(r), r.mac)

    obs = dict(episode=1, step=5, vehicle_id="rl_highway.12", slot=3, edge_id="inflow_highway",
               features=[0.5] * b.features, feature_names=["f"] * b.features)
    full_roster = dict(episode=1, step=5, entries=[m.RosterEntry(slot=s, vehicle_id=f"rl_highway.{s}")
                                                   for s in range(b.pool)],
                       unbound_vehicle_ids=[f"human_ramp.{i}" for i in range(b.vehicles - b.pool)])
    replayed_roster = full_roster | dict(entries=full_roster["entries"][:6],
                                         unbound_vehicle_ids=full_roster["unbound_vehicle_ids"][:34])
    cmd = dict(episode=1, step=5, vehicle_id="rl_highway.12", slot=3, accel=-1.0, policy_hash="0" * 16, seq=2**62)
    gate = CommandGate(keys)
    count = lambda: None  # noqa: E731
    on_obs = bounded(m.Observation, b.observation_bytes(), lambda msg: refusal(keys, b, 3, msg), count)
    on_roster = bounded(m.FleetRoster, b.roster_bytes(), roster_check, count)
    on_cmd = bounded(m.AccelCmd, Bounds.command_bytes(), lambda msg: gate.check(3, msg), count)
    obs_topic, cmd_topic = "av/slot_3/observation", "av/slot_3/accel_cmd"
    return {
        "observation, 240 KB (oversized)": (m.Observation, obs_topic,
                                            m.Observation(features=[0.0] * 60_000, mac=b"x" * 32), on_obs),
        "observation, forged": (m.Observation, obs_topic, m.Observation(**obs, mac=b"x" * 32), on_obs),
        "observation, replayed": (m.Observation, obs_topic,
                                  signed(m.Observation(**obs), auth.observation_bytes, keys.bridge), on_obs),
        "roster, 20,000 entries (oversized)": (m.FleetRoster, "fleet/roster", m.FleetRoster(
            entries=[m.RosterEntry(vehicle_id=f"rl_highway.{i}") for i in range(20_000)]), on_roster),
        f"roster, forged at the bound ({b.vehicles} vehicles)": (
            m.FleetRoster, "fleet/roster", m.FleetRoster(**full_roster, mac=b"x" * 32), on_roster),
        "roster, replayed (6 slots bound, 40 vehicles)": (
            m.FleetRoster, "fleet/roster", signed(m.FleetRoster(**replayed_roster), auth.roster_bytes, keys.bridge),
            on_roster),
        "command, 64 KB (oversized)": (m.AccelCmd, cmd_topic, m.AccelCmd(vehicle_id="v" * 65_536), on_cmd),
        "command, forged": (m.AccelCmd, cmd_topic, m.AccelCmd(**cmd, mac=b"x" * 32), on_cmd),
        "command, replayed": (m.AccelCmd, cmd_topic, signed(m.AccelCmd(**cmd), auth.command_bytes, keys.slot(3)),
                              on_cmd),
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
    for i in range(n):
        pub.publish(raw)
        if not i % topics.DEPTH:  # the writer keeps DEPTH: let the reader take them in as they go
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
        raise RuntimeError(f"{topic}: {taken} of {n} messages waited on the reader")
    return cost


def _measure(count: int, pool: int, domain_id: int | None, log_dir: str, q) -> None:
    """The child process: every kind's cost in µs per message, or the error, onto ``q``."""
    try:
        if domain_id is not None:
            os.environ["ROS_DOMAIN_ID"] = str(domain_id)
        import av_msgs.msg as m
        import rclpy

        from fleet_contract import auth, rosenv
        from fleet_control.message_bounds import largest_bounds

        context = rosenv.init(log_dir=log_dir)
        node = rclpy.create_node("flood_cost", context=context)
        keys, b = auth.FleetKeys(auth.new_key()), largest_bounds(pool)
        try:
            q.put({"bounds": repr(b), "us_per_message": {
                name: 1e6 * drain_cost(node, *kind, count) for name, kind in kinds(m, keys, b).items()}})
        finally:
            node.destroy_node()
            context.try_shutdown()
    except Exception as e:  # noqa: BLE001 - the parent raises it
        q.put({"error": f"{type(e).__name__}: {e}"})


def section_flood(count: int, pool: int, log_dir: str, domain_id: int | None) -> dict:
    from fleet_contract import topics

    if count > topics.READER_DEPTH:
        raise ValueError(f"at most {topics.READER_DEPTH} messages per kind, the reader's depth")
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    proc = ctx.Process(target=_measure, args=(count, pool, domain_id, log_dir, q))
    proc.start()
    got = q.get()
    proc.join()
    if "error" in got:
        raise RuntimeError(f"flood section: {got['error']}")
    return {"count": count, "pool": pool, "reader_depth": topics.READER_DEPTH, **got}


def markdown(res: dict) -> list[str]:
    return [f"## What a flood costs a receiver (reader depth {res['reader_depth']}, {res['count']} messages per "
            f"kind, the bounds of a pool of {res['pool']})", "",
            "CPU per message of a raw take and the receive path's checks (docs/SECURITY.md, \"Flooding\").", "",
            "| message | µs per message |", "|---|---|",
            *(f"| {name} | {us:.1f} |" for name, us in res["us_per_message"].items())]
