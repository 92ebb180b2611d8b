"""av_msgs crosses a real process boundary: every message type and the service, over DDS."""

import math

import pytest
from rosutil import ros_node, spin_until

pytestmark = pytest.mark.ros


def _samples():
    from av_msgs.msg import AccelCmd, FleetRoster, FleetState, Observation, RosterEntry
    from builtin_interfaces.msg import Time
    from std_msgs.msg import Header

    return {
        "Observation": Observation(
            header=Header(stamp=Time(sec=61, nanosec=500_000_000), frame_id="map"), episode=3, step=123456789012,
            vehicle_id="av_3.7",
            slot=4, position=812.25, speed=13.5, edge_id=":center_0", lane_index=0,
            features=[0.45, -0.01, 0.02, 0.1, 1.0],
            feature_names=["speed", "lead_rel_speed", "lead_gap", "follow_rel_speed", "follow_gap"],
        ),
        "AccelCmd": AccelCmd(header=Header(stamp=Time(sec=7), frame_id="map"), episode=3, step=7, vehicle_id="av_3.7", slot=4, accel=-1.25,
                             policy_hash="ab" * 32, neighbours_used=3, seq=2**40),
        "RosterEntry": RosterEntry(slot=2, vehicle_id="av_0.1"),
        "FleetRoster": FleetRoster(
            header=Header(stamp=Time(sec=9), frame_id="map"), episode=3, step=9, entries=[RosterEntry(slot=0, vehicle_id="a"),
                                                RosterEntry(slot=5, vehicle_id="b")],
            unbound_vehicle_ids=["c", "d"],
        ),
        "FleetState": FleetState(
            header=Header(stamp=Time(sec=12), frame_id="map"), run_id="0f" * 16, started_ns=2**62, swaps=2,
            last_nonce=2**50, policy_path="/ckpt/b", policy_hash="cd" * 8, policy_from_step=40,
        ),
    }


def _fields(msg):
    """Comparable plain values of a message (float32 arrays compared approximately)."""
    out = {}
    for name in msg.get_fields_and_field_types():
        value = getattr(msg, name)
        if hasattr(value, "get_fields_and_field_types"):
            value = _fields(value)
        elif isinstance(value, list) and value and hasattr(value[0], "get_fields_and_field_types"):
            value = [_fields(v) for v in value]
        elif not isinstance(value, (str, int, float)):
            value = list(value)
        out[name] = value
    return out


def test_every_message_type_and_the_service_cross_processes(spawn):
    import av_msgs.msg
    from av_msgs.srv import LoadPolicy

    from avfleet.ros_echo import MESSAGE_TYPES, echo_qos

    prefix = "/test_echo"
    echo = spawn("avfleet.ros_echo", "--prefix", prefix)
    samples = _samples()
    assert set(samples) == set(MESSAGE_TYPES)

    with ros_node("test_av_msgs") as (node, executor):
        got = {}
        pubs = {}
        for name in MESSAGE_TYPES:
            t = getattr(av_msgs.msg, name)
            pubs[name] = node.create_publisher(t, f"{prefix}/in/{name}", echo_qos())
            node.create_subscription(t, f"{prefix}/out/{name}",
                                     lambda m, n=name: got.setdefault(n, m), echo_qos())
        spin_until(executor, lambda: all(p.get_subscription_count() for p in pubs.values())
                   and all(node.count_publishers(f"{prefix}/out/{n}") for n in MESSAGE_TYPES),
                   20, f"discovery of the echo process (log: {echo.log_path})")

        def all_echoed():
            # Matching on our side does not mean the echo's writers matched our readers yet:
            # resend what has not come back.
            for n in MESSAGE_TYPES:
                if n not in got:
                    pubs[n].publish(samples[n])
            return len(got) == len(MESSAGE_TYPES)

        spin_until(executor, all_echoed, 20, "the echoes")

        for name in MESSAGE_TYPES:
            sent, back = _fields(samples[name]), _fields(got[name])
            if name == "Observation":
                assert back.pop("features") == pytest.approx(sent.pop("features"), rel=1e-6)
            assert back == sent, name

        client = node.create_client(LoadPolicy, f"{prefix}/load_policy")
        spin_until(executor, client.service_is_ready, 20, "the load_policy service")
        future = client.call_async(LoadPolicy.Request(path="/tmp/ckpt", at_step=42))
        spin_until(executor, future.done, 20, "the service response")
        response = future.result()
        assert response.success
        assert "at step 42" in response.message
        assert len(response.policy_hash) == 64
    assert echo.poll() is None, "the echo process died during the test"


def test_observation_features_are_float32():
    from av_msgs.msg import Observation

    m = Observation(features=[1 / 3])
    assert m.features[0] != 1 / 3 and math.isclose(m.features[0], 1 / 3, rel_tol=1e-6)


def test_a_plain_load_policy_request_means_the_next_step():
    """`ros2 service call .../load_policy av_msgs/srv/LoadPolicy "{path: X}"` must not ask for step 0."""
    from av_msgs.srv import LoadPolicy

    assert LoadPolicy.Request().at_step == -1
    assert LoadPolicy.Request(path="x").at_step == -1
