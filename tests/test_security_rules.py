"""No one else drives, by hand: the keys and key files, the signed encodings and MACs, the command and
request gates, and the size bounds checked before any MAC.

The derivation and encoding rules, key-file permissions, the gates' rules and the message bounds, each
by hand; the real fleets (an attacker on the domain, two fleets side by side) are in
test_security_attacks.py.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import time
from types import SimpleNamespace

import pytest
from fleet_util import avfleet
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet_contract import auth, bounds
from fleet_contract.bounds import Bounds
from sumo_bridge_node.inbox import CommandGate


# -- keys, key files, MACs -------------------------------------------------------------------------
def test_keys_derive_by_label_as_documented():
    master = bytes(range(32))
    keys = auth.FleetKeys(master)
    assert keys.slot(3) == hmac.new(master, b"avfleet-v1/slot/3", hashlib.sha256).digest()
    assert keys.bridge == hmac.new(master, b"avfleet-v1/bridge", hashlib.sha256).digest()
    assert keys.swap == hmac.new(master, b"avfleet-v1/swap", hashlib.sha256).digest()
    assert keys.swap_reply == hmac.new(master, b"avfleet-v1/swap-reply", hashlib.sha256).digest()
    assert len({keys.slot(0), keys.slot(1), keys.bridge, keys.swap, keys.swap_reply}) == 5
    with pytest.raises(auth.AuthError, match="32 bytes"):
        auth.FleetKeys(b"short")


def _header(sec, nanosec, frame_id="map"):
    return SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec), frame_id=frame_id)


def _observation(**kw):
    base = dict(header=_header(3, 500_000_000), episode=1, step=7, vehicle_id="rl_0", slot=2,
                position=400.0, speed=12.5, edge_id="inflow_highway", lane_index=0, features=[0.1, 0.2],
                feature_names=["a", "b"])
    return SimpleNamespace(**(base | kw))


names = st.text(max_size=6)
u32 = st.integers(0, 2**32 - 1)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_every_field_of_an_observation_is_covered(data):
    """Changing any one field, or moving text from one string field to the next, changes the bytes."""
    a = _observation(vehicle_id=data.draw(names), edge_id=data.draw(names),
                     features=data.draw(st.lists(st.floats(width=32, allow_nan=False), max_size=4)),
                     feature_names=data.draw(st.lists(names, max_size=3)))
    field = data.draw(st.sampled_from(["episode", "step", "slot", "position", "speed", "lane_index", "vehicle_id",
                                       "edge_id", "features", "feature_names", "header", "shift"]))
    if field == "shift":  # the same characters, split between two fields differently
        joined = a.vehicle_id + a.edge_id
        cut = data.draw(st.integers(0, len(joined)))
        b = _observation(**(vars(a) | {"vehicle_id": joined[:cut], "edge_id": joined[cut:]}))
        if (b.vehicle_id, b.edge_id) == (a.vehicle_id, a.edge_id):
            return
    else:
        new = {"episode": u32, "step": st.integers(0, 2**64 - 1), "slot": u32, "lane_index": st.integers(-2**31, 2**31 - 1),
               "position": st.floats(allow_nan=False), "speed": st.floats(allow_nan=False), "vehicle_id": names,
               "edge_id": names, "features": st.lists(st.floats(width=32, allow_nan=False), max_size=4),
               "feature_names": st.lists(names, max_size=3),
               "header": st.builds(_header, st.integers(0, 2**31 - 1), u32, names)}[field]
        value = data.draw(new.filter(lambda v: v != getattr(a, field)))
        b = _observation(**(vars(a) | {field: value}))
    assert auth.observation_bytes(a) != auth.observation_bytes(b)


def test_kinds_never_share_an_encoding_and_float32_is_exact():
    import numpy as np

    cmd = SimpleNamespace(header=_header(0, 0), episode=0, step=4, vehicle_id="rl_0", slot=2, accel=0.5,
                          policy_hash="h", neighbours_used=1, seq=10)
    roster = SimpleNamespace(header=_header(0, 0), episode=0, step=4, entries=[],
                             unbound_vehicle_ids=[])
    tags = {auth.command_bytes(cmd)[:12], auth.observation_bytes(_observation())[:12], auth.roster_bytes(roster)[:12]}
    assert len(tags) == 3
    x = np.float32(0.1)
    assert auth.observation_bytes(_observation(features=np.array([x]))) == \
        auth.observation_bytes(_observation(features=[float(x)]))
    with_entry = SimpleNamespace(**(vars(roster) | {"entries": [SimpleNamespace(slot=1, vehicle_id="rl_1")]}))
    assert auth.roster_bytes(with_entry) != auth.roster_bytes(roster)


def test_key_files_are_private_and_never_overwritten(tmp_path):
    path = auth.write_key_file(tmp_path / "k")
    assert os.stat(path).st_mode & 0o777 == 0o600
    key = auth.read_key_file(path)
    assert len(key) == 32 and path.read_text().strip() == key.hex()
    with pytest.raises(auth.AuthError, match="never overwritten"):
        auth.write_key_file(path)
    os.chmod(path, 0o644)
    with pytest.raises(auth.AuthError, match="readable or writable by others .*chmod 600"):
        auth.read_key_file(path)
    bad = tmp_path / "bad"
    bad.write_text("xyz\n")
    os.chmod(bad, 0o600)
    with pytest.raises(auth.AuthError, match="64 hex digits"):
        auth.read_key_file(bad)
    with pytest.raises(auth.AuthError, match="No such file"):
        auth.read_key_file(tmp_path / "none")


def test_keygen_cli(tmp_path):
    r = avfleet({}, "keygen", str(tmp_path / "fleet.key"), "--json", str(tmp_path / "k.json"))
    assert r.returncode == 0 and "mode 0600" in r.stdout
    assert json.loads((tmp_path / "k.json").read_text())["mode"] == "0600"
    assert auth.read_key_file(tmp_path / "fleet.key")
    again = avfleet({}, "keygen", str(tmp_path / "fleet.key"))
    assert again.returncode == 2 and "never overwritten" in again.stderr and "Traceback" not in again.stderr


def _cmd(**kw):
    base = dict(header=_header(0, 0), episode=0, step=4, vehicle_id="rl_0", slot=2, accel=0.5, policy_hash="h",
                neighbours_used=1, seq=10, mac=b"")
    return SimpleNamespace(**(base | kw))


def test_command_gate_checks_mac_slot_and_sequence():
    keys = auth.FleetKeys(auth.new_key())
    gate = CommandGate(keys)

    def sign(c, key=None):
        c.mac = auth.mac(key or keys.slot(c.slot), auth.command_bytes(c))
        return c

    assert gate.check(2, _cmd()) == "unauthenticated"
    assert gate.check(2, sign(_cmd(), keys.slot(3))) == "forged"         # another slot's key
    assert gate.check(2, sign(_cmd(), keys.bridge)) == "forged"
    assert gate.check(2, sign(_cmd(slot=3))) == "misslotted"             # slot 3's command on slot 2's topic
    tampered = sign(_cmd())
    tampered.accel = -1.5
    assert gate.check(2, tampered) == "forged"                           # every field is covered
    good = sign(_cmd())
    assert gate.check(2, good) is None
    assert gate.check(2, good) == "replayed"
    assert gate.check(2, sign(_cmd(seq=9))) == "replayed"
    assert gate.check(2, sign(_cmd(seq=11))) is None
    assert gate.check(1, sign(_cmd(slot=1, seq=1))) is None              # sequences are per slot


SERVICE = "/f/fleet/load_policy"
RUN = "a" * 32


def _request(keys, path="/ckpt", at_step=-1, run_id=RUN, ttl_s=30.0, service=SERVICE):
    return auth.sign_request(keys, service, SimpleNamespace(path=path, at_step=at_step, run_id="", expires_ns=0,
                                                            nonce=0, mac=b""), run_id, auth.deadline_ns(ttl_s))


def _reply(**kw):
    return SimpleNamespace(**({"success": True, "message": "ok", "policy_hash": "h", "nonce": 0, "mac": b""} | kw))


def _state(keys, run_id=RUN, started_ns=1, swaps=0, last_nonce=0, sign=True, clock_s=0, from_step=-1):
    s = SimpleNamespace(header=_header(clock_s, 0), run_id=run_id, started_ns=started_ns, swaps=swaps,
                        last_nonce=last_nonce, policy_path="", policy_hash="", policy_from_step=from_step, mac=b"")
    if sign:
        s.mac = auth.mac(keys.bridge, auth.state_bytes(s))
    return s


def test_request_gate_binds_service_run_and_deadline_and_refuses_replays():
    keys = auth.FleetKeys(auth.new_key())
    gate = auth.RequestGate(keys, run_id=RUN)
    now = time.time_ns()
    req = _request(keys)
    assert gate.check("/other/fleet/load_policy", req, now) == "forged"
    assert gate.check(SERVICE, SimpleNamespace(**(vars(req) | {"mac": b""})), now) == "unauthenticated"
    assert gate.check(SERVICE, SimpleNamespace(**(vars(req) | {"path": "/x"})), now) == "forged"
    assert gate.check(SERVICE, _request(keys, run_id="b" * 32), now) == "other_run"
    assert gate.check(SERVICE, _request(keys, ttl_s=-1), now) == "expired"
    assert gate.check(SERVICE, req, now) is None
    older = req
    newer = _request(keys, path="/c", at_step=5)
    assert newer.nonce > older.nonce and gate.check(SERVICE, newer, now) is None
    assert gate.check(SERVICE, older, now) == "replayed"
    assert auth.RequestGate(keys).check(SERVICE, _request(keys), now) == "no_run"  # no state heard yet


def test_a_resent_request_gets_the_same_signed_answer_and_nothing_more():
    keys = auth.FleetKeys(auth.new_key())
    gate = auth.RequestGate(keys, run_id=RUN)
    req = _request(keys)
    assert gate.check(SERVICE, req, time.time_ns()) is None
    first = gate.answer(SERVICE, req, _reply(message="slot 0: staged"))
    assert auth.reply_is_authentic(keys, SERVICE, req, first)
    # sent again (its answer lost), even past its deadline: the same answer, no new acceptance
    assert gate.check(SERVICE, req, time.time_ns() + 10**12) == auth.RESENT
    again = gate.resend(_reply(success=False, message=""))
    assert (again.success, again.message, bytes(again.mac)) == (True, "slot 0: staged", bytes(first.mac))
    assert gate.last_nonce == req.nonce


def test_a_reply_is_bound_to_its_request_and_the_reply_key():
    keys = auth.FleetKeys(auth.new_key())
    req, other = _request(keys), _request(keys)
    reply = auth.sign_reply(keys, SERVICE, req, _reply())
    assert auth.reply_is_authentic(keys, SERVICE, req, reply)
    assert not auth.reply_is_authentic(keys, SERVICE, other, reply)                       # another request
    assert not auth.reply_is_authentic(keys, "/g/fleet/load_policy", req, reply)          # another service
    assert not auth.reply_is_authentic(keys, SERVICE, req, SimpleNamespace(**(vars(reply) | {"success": False})))
    assert not auth.reply_is_authentic(keys, SERVICE, req, _reply(nonce=req.nonce))        # a stranger's: no MAC
    stranger = auth.FleetKeys(auth.new_key())
    assert not auth.reply_is_authentic(keys, SERVICE, req, auth.sign_reply(stranger, SERVICE, req, _reply()))
    assert keys.swap_reply == auth.derive(keys._fleet_key, "swap-reply") != keys.swap


def test_the_replay_floor_and_the_run_come_from_the_newest_authentic_state():
    keys = auth.FleetKeys(auth.new_key())
    before = _request(keys)  # accepted by the fleet before this gate (a restarted controller's) existed
    gate = auth.RequestGate(keys)
    assert not gate.observe(_state(keys, last_nonce=before.nonce, sign=False))
    assert not gate.observe(_state(auth.FleetKeys(auth.new_key()), last_nonce=before.nonce))
    assert gate.run_id is None
    assert gate.observe(_state(keys, last_nonce=before.nonce, swaps=1))
    assert gate.check(SERVICE, before, time.time_ns()) == "replayed"
    assert not gate.observe(_state(keys, last_nonce=0, swaps=0))  # an older state of the run: ignored
    assert gate.floor == before.nonce
    assert gate.check(SERVICE, _request(keys), time.time_ns()) is None
    # a newer run (a later start) takes over: the old run's requests are another run's
    assert gate.observe(_state(keys, run_id="c" * 32, started_ns=2))
    assert gate.check(SERVICE, _request(keys), time.time_ns()) == "other_run"
    assert not gate.observe(_state(keys, started_ns=1, swaps=5))
    # the same swap published again later on the fleet's clock (once it has taken effect) is newer
    assert gate.observe(_state(keys, run_id="c" * 32, started_ns=2, clock_s=40, from_step=-1))
    assert not gate.observe(_state(keys, run_id="c" * 32, started_ns=2, clock_s=30, from_step=50))


def test_rejection_log_throttles_per_sender_and_kind():
    log = auth.RejectionLog(every_s=5.0)
    lines = [log.note("slot 1", "forged", t) for t in (0.0, 1.0, 2.0, 6.0, 7.0)]
    assert lines[0].startswith("slot 1: rejected a message (forged)")
    assert lines[1] is None and lines[2] is None and lines[4] is None
    assert lines[3] == "slot 1: 3 more rejected (forged) in 6 s, 4 in all"
    assert log.note("slot 2", "forged", 1.0) is not None and log.note("slot 1", "replayed", 1.0) is not None
    assert log.by_reason() == {"forged": 6, "replayed": 1}


# -- size bounds, before any MAC -------------------------------------------------------------------
def _roster(entries=0, unbound=0, id_chars=8):
    vid = "v" * id_chars
    return SimpleNamespace(header=_header(0, 0), episode=0, step=4, mac=b"\0" * 32,
                           entries=[SimpleNamespace(slot=s, vehicle_id=vid) for s in range(entries)],
                           unbound_vehicle_ids=[vid] * unbound)


@pytest.fixture
def no_mac(monkeypatch):
    """Any MAC computed fails the test: a message over a bound is refused before its MAC."""
    def refuse(*_):
        raise AssertionError("a MAC was computed")

    monkeypatch.setattr(auth, "mac", refuse)


def test_size_bounds_derive_from_what_the_fleet_sends():
    from fleet_control.message_bounds import largest_bounds, scenario_bounds
    from merge_scenario import FEATURE_NAMES, get_scenario

    b = scenario_bounds(get_scenario("merge2"), pool=6)
    assert (b.features, b.pool) == (len(FEATURE_NAMES), 6)
    assert b.vehicles == 900 // 5 + 8  # merge2: 900 m of one-lane road, 5 m vehicles; 2 junctions
    assert largest_bounds(6).vehicles > b.vehicles
    assert max(map(len, FEATURE_NAMES)) <= bounds.NAME_CHARS


def test_messages_at_the_bounds_pass_and_one_over_is_oversized_before_any_mac(no_mac):
    from av_agent_node.node import Neighbourhood, refusal

    b = Bounds(features=5, pool=6, vehicles=10)
    keys = auth.FleetKeys(bytes(32))
    at = _observation(features=[0.0] * 5, feature_names=["n" * bounds.NAME_CHARS] * 5, slot=2,
                      vehicle_id="v" * bounds.ID_CHARS, edge_id="e" * bounds.ID_CHARS, mac=b"\0" * 32)
    assert b.observation(at)
    for field, value in [("features", [0.0] * 6), ("feature_names", ["n"] * 6), ("vehicle_id", "v" * 33),
                         ("edge_id", "e" * 33), ("feature_names", ["n" * 33]), ("mac", b"\0" * 33),
                         ("header", _header(0, 0, "m" * 17))]:
        over = _observation(**(vars(at) | {field: value}))
        assert not b.observation(over) and refusal(keys, b, 2, over) == "oversized", field
    assert b.roster(_roster(entries=6, unbound=10, id_chars=bounds.ID_CHARS))
    dropped = []
    hub = SimpleNamespace(bounds=b, _drop=lambda kind, reason: dropped.append((kind, reason)))
    for over in (_roster(entries=7), _roster(unbound=11), _roster(entries=1, id_chars=33),
                 _roster(unbound=1, id_chars=33)):
        assert not b.roster(over)
        Neighbourhood._on_roster(hub, over)
    assert dropped == [("roster", "oversized")] * 4
    gate = CommandGate(keys)
    cmd = _cmd(vehicle_id="v" * bounds.ID_CHARS, policy_hash="h" * bounds.HASH_CHARS, mac=b"\0" * 32)
    assert Bounds.command(cmd)
    for field, value in [("vehicle_id", "v" * 33), ("policy_hash", "h" * 17), ("mac", b"\0" * 33)]:
        assert gate.check(2, _cmd(**(vars(cmd) | {field: value}))) == "oversized", field


def test_a_flood_of_oversized_messages_costs_no_mac():
    """A 240 KB observation and a 20,000-entry roster are refused in a few length checks."""
    b = Bounds(features=5, pool=20, vehicles=352)
    huge = _observation(features=[0.0] * 60_000)
    roster = _roster(entries=20_000)
    assert not b.observation(huge) and not b.roster(roster)
