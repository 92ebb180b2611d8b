"""The bridge applies only valid commands for the current step, and counts every rejection."""

from __future__ import annotations

import json
import math
import time

import pytest
from rosutil import ros_node, signed, spin_until

from sumo_bridge_node.inbox import CommandInbox

BOUNDS = (-1.5, 1.5)


def _inbox():
    box = CommandInbox(BOUNDS)
    box.open(episode=1, step=10, bindings={0: "av.0", 2: "av.2"}, now=100.0)
    return box


@pytest.mark.parametrize("kwargs, reason", [
    ({"step": 9}, "stale"), ({"episode": 0, "step": 50}, "stale"), ({"step": 11}, "future"),
    ({"slot": 1}, "misaddressed"), ({"vehicle_id": "av.2"}, "misaddressed"),
    ({"accel": math.nan}, "nonfinite"), ({"accel": -math.inf}, "nonfinite"),
    ({"accel": 1.5001}, "out_of_range"), ({"accel": -2.0}, "out_of_range"),
])
def test_inbox_rejects_each_kind(kwargs, reason):
    box = _inbox()
    cmd = dict(slot=0, episode=1, step=10, vehicle_id="av.0", accel=0.5, policy_hash="h",
               neighbours_used=1, now=100.01) | kwargs
    assert box.offer(**cmd) == reason
    assert box.rejected == {reason: 1} and box.accepted == {} and not box.complete


def test_inbox_accepts_the_first_valid_command_per_slot():
    box = _inbox()
    assert box.offer(0, 1, 10, "av.0", -1.5, "h1", 2, now=100.004) is None
    assert box.offer(0, 1, 10, "av.0", 1.0, "h1", 2, now=100.005) == "duplicate"
    assert not box.complete and box.missing == 1 and box.missing_slots == {2}
    assert box.offer(2, 1, 10, "av.2", 1.5, "h2", 0, now=100.006) is None
    assert box.complete and box.missing == 0 and box.missing_slots == set()
    assert box.actions() == {"av.0": -1.5, "av.2": 1.5}
    assert box.hashes == {0: "h1", 2: "h2"} and box.neighbours == {0: 2, 2: 0}
    assert box.latencies_ms == pytest.approx([4.0, 6.0])
    box.open(1, 11, {0: "av.0"}, now=101.0)  # counters survive, the step's state does not
    assert box.accepted == {} and box.rejected == {"duplicate": 1}


@pytest.mark.ros
def test_bridge_rejects_and_counts_bad_commands_over_ros(spawn, tmp_path, fleet_key):
    import av_msgs.msg

    from fleet_contract import auth, topics

    # Slot 0 is bound from step 6 (merge2, seed 0): six answered steps (6-11), then two quiet ones (12, 13).
    # The deadline is a liveness bound, not a race: an answer sent from the observation's callback
    # arrives in milliseconds, and only the two quiet steps wait it out.
    bridge = spawn("avfleet.cli", "bridge", "--scenario", "merge2", "--horizon", "14", "--pool", "1",
                   "--deadline", "3", "--out", str(tmp_path / "bridge"), "--key-file", fleet_key.path, name="bridge")
    sent = {"stale": 0, "future": 0, "misaddressed": 0, "nonfinite": 0, "out_of_range": 0, "valid": 0,
            "unauthenticated": 0, "forged": 0, "misslotted": 0, "replayed": 0}
    seq = iter(range(1, 10**6))
    other = auth.FleetKeys(auth.new_key())  # another fleet's key
    # named as a controller and its helper are, since the bridge waits for its controllers by name
    with ros_node("av_controller_0") as (node, executor):
        import rclpy

        helper = rclpy.create_node("_av_controller_0_listen", context=node.context)
        executor.add_node(helper)
        pub = node.create_publisher(av_msgs.msg.AccelCmd, topics.accel_cmd(0), topics.reliable())

        def on_obs(m):
            if sent["valid"] >= 6:
                return  # from now on: no command at all, so the bridge falls back to IDM
            # As a real controller does: a command sent before DDS matched the bridge's reader is lost.
            # DDS matches in its own threads, so waiting here blocks nothing it needs.
            matched_by = time.monotonic() + 30
            while pub.get_subscription_count() == 0:
                assert time.monotonic() < matched_by, "the bridge never matched the command topic"
                time.sleep(0.01)
            good = dict(episode=m.episode, step=m.step, vehicle_id=m.vehicle_id, slot=0,
                        accel=0.5, policy_hash="fake", neighbours_used=0)

            def send(kind, **bad):
                cmd = signed(fleet_key.keys, av_msgs.msg.AccelCmd(**(good | bad), seq=next(seq)))
                pub.publish(cmd)
                sent[kind] += 1
                return cmd

            send("nonfinite", accel=math.nan)
            send("nonfinite", accel=math.inf)
            send("out_of_range", accel=5.0)
            send("misaddressed", vehicle_id="nobody")
            send("future", step=m.step + 1)
            if m.step > 0:
                send("stale", step=m.step - 1)
            valid = send("valid")
            pub.publish(av_msgs.msg.AccelCmd(**good, seq=next(seq)))  # no MAC
            sent["unauthenticated"] += 1
            pub.publish(signed(other, av_msgs.msg.AccelCmd(**good, seq=next(seq))))
            sent["forged"] += 1
            pub.publish(signed(fleet_key.keys, av_msgs.msg.AccelCmd(**(good | {"slot": 1}), seq=next(seq))))
            sent["misslotted"] += 1
            pub.publish(valid)  # a copy of an authentic command: its sequence number is not above the last
            sent["replayed"] += 1

        node.create_subscription(av_msgs.msg.Observation, topics.observation(0), on_obs, topics.reliable())
        helper.create_subscription(av_msgs.msg.FleetRoster, topics.ROSTER, lambda m: None, topics.reliable())
        # the bridge also waits for each controller's reader of the fleet's state
        node.create_subscription(av_msgs.msg.FleetState, topics.STATE, lambda m: None, topics.state())
        spin_until(executor, lambda: bridge.poll() is not None, 120, f"the bridge to finish ({bridge.log_path})")
        helper.destroy_node()
    assert bridge.returncode == 0, bridge.log_path.read_text()[-2000:]
    res = json.loads((tmp_path / "bridge" / "bridge.json").read_text())
    rejected = res["commands_rejected"]
    for kind in sent.keys() - {"valid"}:
        assert rejected[kind] == sent[kind], kind
    assert rejected["total"] == sum(v for k, v in sent.items() if k != "valid")
    (ep,) = res["episodes"]
    assert ep["commands_applied"] == sent["valid"] == 6
    assert ep["commands_missing"] > 0  # the steps after the fake controller went quiet
    log = bridge.log_path.read_text()
    # each kind logged once at first, then at most every few seconds with its running total
    assert "slot 0: rejected a message (misaddressed)" in log
    assert log.count("rejected a message") == 8  # every kind but stale (normal in free-run)
    assert log.count("[WARN]") < 20
