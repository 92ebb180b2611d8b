"""The roadside unit's view by hand: its key and encoding, the av_msgs round trip through a raw
subscription's callback, and every forgery refused with its reason counted and never kept."""

from __future__ import annotations

import hashlib
import hmac
import logging
import struct

import pytest

from fleet_contract import auth, bounds
from fleet_contract.bounds import Bounds
from fleet_control.refusals import Drops
from fleet_control.roadside_view import RoadsideHearing
from merge_scenario.roadside import RampVehicle

KEYS = auth.FleetKeys(bytes(range(32)))
BOUNDS = Bounds(features=5, pool=6, vehicles=10)
ROWS = [RampVehicle("human_ramp.3", 1, 112.5, 8.25, 12.5), RampVehicle("human_ramp.2", 1, 160.0, 11.0, 60.0)]


def view(episode=0, step=7, rows=ROWS, key=KEYS.roadside, range_m=200.0, sec=7, frame_id="map"):
    """A RoadsideView as the roadside node builds it, signed under ``key`` (None: unsigned)."""
    from av_msgs.msg import RampVehicle as Row
    from av_msgs.msg import RoadsideView
    from builtin_interfaces.msg import Time
    from std_msgs.msg import Header

    msg = RoadsideView(header=Header(stamp=Time(sec=sec, nanosec=500_000_000), frame_id=frame_id), episode=episode,
                       step=step, range_m=range_m, vehicles=[Row(vehicle_id=r.vehicle_id, merge=r.merge,
                                                                 position=r.position, speed=r.speed,
                                                                 merge_distance=r.merge_distance) for r in rows])
    if key is not None:
        msg.mac = auth.mac(key, auth.roadside_bytes(msg))
    return msg


class Receiver:
    """A controller process's roadside hearing behind its raw subscription's callback."""

    def __init__(self):
        from av_msgs.msg import RoadsideView

        from fleet_contract.bounds import bounded

        self.drops = Drops(logging.getLogger("test_roadside"), "test")
        self.hearing = RoadsideHearing(KEYS, BOUNDS, self.drops)
        self.take = bounded(RoadsideView, BOUNDS.roadside_bytes(), self.hearing.offer, self.hearing.oversized)

    def send(self, msg) -> None:
        from rclpy.serialization import serialize_message

        self.take(serialize_message(msg) if not isinstance(msg, bytes) else msg)


def test_the_roadside_key_derives_by_its_label_and_is_no_other():
    master = bytes(range(32))
    assert KEYS.roadside == hmac.new(master, b"avfleet-v1/roadside", hashlib.sha256).digest()
    assert KEYS.roadside not in {KEYS.bridge, KEYS.swap, KEYS.swap_reply, KEYS.slot(0)}


def test_the_encoding_by_hand():
    msg = view(rows=ROWS[:1])
    expected = (b"RoadsideView\0" + struct.pack(">iI", 7, 500_000_000) + struct.pack(">I", 3) + b"map"
                + struct.pack(">IQdI", 0, 7, 200.0, 1)
                + struct.pack(">I", 12) + b"human_ramp.3" + struct.pack(">Iddd", 1, 112.5, 8.25, 12.5))
    assert auth.roadside_bytes(msg) == expected
    assert msg.mac.tobytes() == hmac.new(KEYS.roadside, expected, hashlib.sha256).digest()


def test_a_signed_view_round_trips_and_is_kept():
    rx = Receiver()
    rx.send(view(step=7))
    got = rx.hearing.view
    assert (got.episode, got.step, got.stamp_s, got.range_m) == (0, 7, 7.5, 200.0)
    assert got.vehicles == tuple(ROWS)  # every number exact: float64 on the wire
    rx.send(view(step=8, rows=[]))  # an empty ramp is a view too
    assert (rx.hearing.view.step, rx.hearing.view.vehicles, rx.hearing.accepted) == (8, (), 2)
    rx.send(view(episode=1, step=0))  # a new episode starts its steps again
    assert (rx.hearing.view.episode, rx.hearing.view.step, rx.hearing.accepted, rx.hearing.vehicles) == (1, 0, 3, 4)
    assert rx.drops.counts() == {}


def _tampered():
    """A signed view, then one field changed after signing: every field is covered by the MAC."""
    for field, change in [("episode", lambda m: setattr(m, "episode", 5)), ("step", lambda m: setattr(m, "step", 9)),
                          ("range_m", lambda m: setattr(m, "range_m", 150.0)),
                          ("stamp", lambda m: setattr(m.header.stamp, "sec", 8)),
                          ("frame_id", lambda m: setattr(m.header, "frame_id", "odom")),
                          ("vehicle_id", lambda m: setattr(m.vehicles[0], "vehicle_id", "human_ramp.9")),
                          ("merge", lambda m: setattr(m.vehicles[0], "merge", 2)),
                          ("position", lambda m: setattr(m.vehicles[0], "position", 113.0)),
                          ("speed", lambda m: setattr(m.vehicles[0], "speed", 0.0)),
                          ("merge_distance", lambda m: setattr(m.vehicles[0], "merge_distance", 13.0)),
                          ("vehicles", lambda m: setattr(m, "vehicles", list(m.vehicles)[:1]))]:
        msg = view(step=20)
        change(msg)
        yield field, msg


@pytest.mark.parametrize("field, msg", list(_tampered()), ids=[f for f, _ in _tampered()])
def test_a_tampered_field_is_forged(field, msg):
    rx = Receiver()
    rx.send(msg)
    assert rx.hearing.view is None and rx.drops.counts() == {"roadside_forged": 1}


def test_every_forgery_is_refused_by_reason_counted_and_never_kept():
    rx = Receiver()
    rx.send(view(step=10))
    kept = rx.hearing.view
    stranger = auth.FleetKeys(bytes(32))
    for msg in [view(step=11, key=stranger.roadside),       # another fleet's key
                view(step=11, key=KEYS.bridge),             # the bridge's key: a view is the roadside key's
                view(step=11, key=None),                    # no MAC
                view(step=10), view(step=3),                # the same step again, an older one
                view(episode=0, step=2**40, key=stranger.roadside),
                view(step=11, rows=[ROWS[0]._replace(vehicle_id="v" * (bounds.ID_CHARS + 1))]),  # an id over its bound
                view(step=11, rows=[ROWS[0]] * (BOUNDS.vehicles + 1)),                          # more vehicles than fit
                view(step=11, rows=[ROWS[0]._replace(speed=float("nan"))]),                     # signed but malformed
                view(step=11, rows=[ROWS[0]._replace(merge_distance=250.0)]),
                view(step=11, rows=[ROWS[0]._replace(merge_distance=-1.0)]),
                view(step=11, rows=[ROWS[0]._replace(merge=0)]),
                view(step=11, rows=[ROWS[0], ROWS[0]]),
                view(step=11, range_m=float("inf")),
                view(step=11, frame_id="odom")]:
        rx.send(msg)
    # a message longer than any view the fleet sends, refused undeserialized
    rx.send(b"\0" * (BOUNDS.roadside_bytes() + 1))
    assert rx.hearing.view is kept and rx.hearing.accepted == 1
    assert rx.drops.counts() == {"roadside_forged": 3, "roadside_unauthenticated": 1, "roadside_replayed": 2,
                                 "roadside_oversized": 3, "roadside_malformed": 7}
    rx.send(view(step=11))  # the fleet's next view is still accepted: no forgery moved the replay floor
    assert rx.hearing.view.step == 11 and rx.hearing.accepted == 2


def test_the_largest_view_within_the_bounds_fits_its_serialized_bound():
    from rclpy.serialization import serialize_message

    rows = [RampVehicle("v" * bounds.ID_CHARS, 1, 1.0, 1.0, 1.0)] * BOUNDS.vehicles
    largest = view(rows=rows, frame_id="f" * bounds.FRAME_CHARS)
    assert BOUNDS.roadside(largest)
    assert len(serialize_message(largest)) <= BOUNDS.roadside_bytes() < 2 * len(serialize_message(largest))
