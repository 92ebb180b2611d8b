"""Message authentication for the fleet: keys, key files and the MAC of every message.

The ROS domain is shared with strangers and the wheels' Fast DDS has no DDS-Security plugins, so
the fleet authenticates at the application level. One secret per fleet (the *fleet key*, 32 random
bytes) sits in a key file only its owner can read. Every part derives its keys from it with
HMAC-SHA256 under a label:

    slot k's commands          HMAC(fleet key, "avfleet-v1/slot/<k>")
    the bridge's messages      HMAC(fleet key, "avfleet-v1/bridge")     (observations, rosters, fleet state)
    the roadside unit's views  HMAC(fleet key, "avfleet-v1/roadside")
    load-policy requests       HMAC(fleet key, "avfleet-v1/swap")
    load-policy replies        HMAC(fleet key, "avfleet-v1/swap-reply")

A message's MAC is HMAC-SHA256 under its key of a canonical encoding of every field but the MAC
itself, prefixed with the message kind, so a MAC of one kind or slot never verifies as another.
Replays are refused by the receivers: commands and requests carry a sequence number that must grow;
observations and rosters belong to one step, and a step already answered is dropped; a roadside
view must be of a later step than the last one accepted. A request also
names its run (the bridge's ``FleetState``) and a deadline; a reply is bound to the request it answers.

No ROS here: the messages are read through their attributes, so everything is testable by hand.
docs/SECURITY.md has the threat model.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import struct
import time
from collections.abc import Iterable
from functools import cache
from pathlib import Path
from typing import Any

KEY_BYTES = 32
MAC_BYTES = 32
_LABEL = b"avfleet-v1/"


class AuthError(ValueError):
    """A key file that cannot be used (missing, malformed, readable by others)."""


# -- keys and key files ----------------------------------------------------------------------------
def new_key() -> bytes:
    return secrets.token_bytes(KEY_BYTES)


def write_key_file(path: str | os.PathLike, key: bytes | None = None) -> Path:
    """Write a fleet key (a new one unless given) to ``path``, created with mode 0600; refuses to
    overwrite an existing file."""
    key = new_key() if key is None else key
    if len(key) != KEY_BYTES:
        raise AuthError(f"a fleet key is {KEY_BYTES} bytes, not {len(key)}")
    p = Path(path)
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise AuthError(f"{p}: exists; a key file is never overwritten (remove it first)") from None
    except OSError as e:
        raise AuthError(f"{p}: {e.strerror}") from None
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return p


def read_key_file(path: str | os.PathLike) -> bytes:
    """The fleet key in ``path``: 64 hex digits, in a regular file no one but its owner can read."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as e:
        raise AuthError(f"key file {p}: {e.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise AuthError(f"key file {p}: not a regular file")
    if st.st_mode & 0o077:
        raise AuthError(f"key file {p}: readable or writable by others (mode {stat.S_IMODE(st.st_mode):o}); "
                        f"chmod 600 {p}")
    text = p.read_text().strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise AuthError(f"key file {p}: expected {2 * KEY_BYTES} hex digits (made by `avfleet keygen`)")
    return key


def derive(fleet_key: bytes, label: str) -> bytes:
    return hmac.new(fleet_key, _LABEL + label.encode(), hashlib.sha256).digest()


class FleetKeys:
    """The keys one fleet key gives: per slot, the bridge's, the roadside unit's, and the swap requests'
    and replies'."""

    def __init__(self, fleet_key: bytes):
        if len(fleet_key) != KEY_BYTES:
            raise AuthError(f"a fleet key is {KEY_BYTES} bytes, not {len(fleet_key)}")
        self._fleet_key = fleet_key
        self.bridge = derive(fleet_key, "bridge")
        self.roadside = derive(fleet_key, "roadside")
        self.swap = derive(fleet_key, "swap")
        self.swap_reply = derive(fleet_key, "swap-reply")
        self.slot = cache(lambda k: derive(self._fleet_key, f"slot/{int(k)}"))

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> FleetKeys:
        return cls(read_key_file(path))


# -- canonical encodings and MACs ------------------------------------------------------------------
# Each kind has one fixed layout: its tag, then its fields in order, integers and floats at fixed
# width (big-endian; floats by their exact bits, so float32 features are exact), strings and
# arrays prefixed by their length. Two different messages never encode alike.
def _str(text: str) -> bytes:
    raw = text.encode()
    return struct.pack(">I", len(raw)) + raw


def _strs(texts: Iterable[str]) -> bytes:
    items = list(texts)
    return struct.pack(">I", len(items)) + b"".join(_str(t) for t in items)


def _floats(values: Iterable[float]) -> bytes:
    items = [float(v) for v in values]
    return struct.pack(f">I{len(items)}d", len(items), *items)


def _header(h: Any) -> bytes:
    """A std_msgs/Header: its stamp and frame id."""
    return struct.pack(">iI", h.stamp.sec, h.stamp.nanosec) + _str(h.frame_id)


def command_bytes(m: Any) -> bytes:
    return b"".join((b"AccelCmd\0", _header(m.header), struct.pack(">IQI", m.episode, m.step, m.slot),
                     _str(m.vehicle_id), struct.pack(">dIQ", m.accel, m.neighbours_used, m.seq),
                     _str(m.policy_hash)))


def observation_bytes(m: Any) -> bytes:
    return b"".join((b"Observation\0", _header(m.header),
                     struct.pack(">IQIddi", m.episode, m.step, m.slot, m.position, m.speed, m.lane_index),
                     _str(m.vehicle_id), _str(m.edge_id), _floats(m.features), _strs(m.feature_names)))


def roster_bytes(m: Any) -> bytes:
    entries = list(m.entries)
    return b"".join((b"FleetRoster\0", _header(m.header), struct.pack(">IQI", m.episode, m.step, len(entries)),
                     b"".join(struct.pack(">I", e.slot) + _str(e.vehicle_id) for e in entries),
                     _strs(m.unbound_vehicle_ids)))


def roadside_bytes(m: Any) -> bytes:
    vehicles = list(m.vehicles)
    return b"".join((b"RoadsideView\0", _header(m.header),
                     struct.pack(">IQdI", m.episode, m.step, m.range_m, len(vehicles)),
                     b"".join(_str(v.vehicle_id) + struct.pack(">Iddd", v.merge, v.position, v.speed, v.merge_distance)
                              for v in vehicles)))


def request_bytes(service: str, r: Any) -> bytes:
    """A load-policy request, bound to the fully qualified service it is sent to, its run and deadline."""
    return b"".join((b"LoadPolicy\0", _str(service), _str(r.path), struct.pack(">q", r.at_step), _str(r.run_id),
                     struct.pack(">QQ", r.expires_ns, r.nonce)))


def reply_bytes(service: str, request_mac: Any, r: Any) -> bytes:
    """A load-policy reply, bound to the service and to the request it answers (its nonce and MAC)."""
    mac_of_request = bytes(request_mac)
    return b"".join((b"LoadPolicyReply\0", _str(service), struct.pack(">QI", r.nonce, len(mac_of_request)),
                     mac_of_request, struct.pack(">?", r.success), _str(r.message), _str(r.policy_hash)))


def state_bytes(m: Any) -> bytes:
    return b"".join((b"FleetState\0", _header(m.header), _str(m.run_id),
                     struct.pack(">QIQ", m.started_ns, m.swaps, m.last_nonce), _str(m.policy_path),
                     _str(m.policy_hash), struct.pack(">q", m.policy_from_step)))


def mac(key: bytes, data: bytes) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()


def verify(key: bytes, data: bytes, tag: Any) -> bool:
    """Whether ``tag`` (bytes or a uint8 sequence) is the MAC of ``data``; constant time."""
    return hmac.compare_digest(mac(key, data), bytes(tag))



# Why a request is refused (RequestGate.check); RESENT is no refusal: the request is the last one
# accepted, sent again because its answer was lost, and gets that answer again with no new effect.
UNAUTHENTICATED, FORGED, NO_RUN, OTHER_RUN, EXPIRED, REPLAYED = (
    "unauthenticated", "forged", "no_run", "other_run", "expired", "replayed")
RESENT = "resent"
# Refusals of requests not signed with the fleet key: their answers are not signed either.
NOT_SIGNED = (UNAUTHENTICATED, FORGED)
# A controller that has not yet heard this run's state refuses with one of these: ask again later.
NOT_YET = (NO_RUN, OTHER_RUN)


def refusal(reason: str) -> str:
    """How a service words a refusal; ``refused_for_now`` reads the reason back."""
    return f"request refused: {reason}"


def refused_for_now(response: Any) -> bool:
    """Whether an authentic answer only says that its service has not yet heard this run's state."""
    return not response.success and response.message.rsplit("request refused: ", 1)[-1] in NOT_YET


def state_is_authentic(keys: FleetKeys, state: Any) -> bool:
    return bool(len(state.mac)) and verify(keys.bridge, state_bytes(state), state.mac)


def _state_order(state: Any) -> tuple:
    stamp = state.header.stamp
    return state.started_ns, state.swaps, state.last_nonce, stamp.sec, stamp.nanosec


class RequestGate:
    """Which load-policy requests a service may act on: a valid MAC under the swap key, for this
    service and this run, before its deadline, with a nonce above the floor.

    The run and the floor come from the bridge's signed ``FleetState`` (``observe``): the floor is
    the higher of the last nonce this gate accepted and the state's ``last_nonce``, so a controller
    restarted mid-run refuses what the fleet accepted before it started. The bridge, which makes the
    run, gives its id at construction."""

    def __init__(self, keys: FleetKeys, run_id: str | None = None):
        self.keys = keys
        self.run_id = run_id
        self.state: Any = None  # the newest authentic FleetState observed
        self.last_nonce = 0
        self._last_mac = b""
        self._reply: Any = None  # the signed answer to the last accepted request

    @property
    def floor(self) -> int:
        return max(self.last_nonce, self.state.last_nonce if self.state is not None else 0)

    def observe(self, state: Any) -> bool:
        """Adopt ``state`` if it is authentic and newer than the one held (a later run, more swaps
        of the same run, or the same swap published again later on the fleet's clock, as it is once
        the swap has taken effect); returns whether it was adopted."""
        if not state_is_authentic(self.keys, state):
            return False
        held = self.state
        if held is not None and _state_order(state) <= _state_order(held):
            return False
        self.state, self.run_id = state, state.run_id
        return True

    def check(self, service: str, request: Any, now_ns: int) -> str | None:
        """None when the request is authentic and fresh (it is then the one ``answer`` caches), RESENT
        for the last accepted one sent again, else the reason it is refused."""
        if not len(request.mac):
            return UNAUTHENTICATED
        if not verify(self.keys.swap, request_bytes(service, request), request.mac):
            return FORGED
        if request.nonce == self.last_nonce and bytes(request.mac) == self._last_mac and self._reply is not None:
            return RESENT
        if self.run_id is None:
            return NO_RUN
        if request.run_id != self.run_id:
            return OTHER_RUN
        if request.nonce <= self.floor:
            return REPLAYED  # before the deadline: a replay is named so, however old
        if request.expires_ns < now_ns:
            return EXPIRED
        self.last_nonce, self._last_mac, self._reply = request.nonce, bytes(request.mac), None
        return None

    def answer(self, service: str, request: Any, response: Any) -> Any:
        """Sign ``response`` to an authentic ``request``; the answer to the accepted one is kept for
        its re-sends."""
        sign_reply(self.keys, service, request, response)
        if request.nonce == self.last_nonce and bytes(request.mac) == self._last_mac:
            self._reply = response
        return response

    def resend(self, response: Any) -> Any:
        """Fill ``response`` with the kept answer (after check() said RESENT)."""
        for name in ("success", "message", "policy_hash", "nonce", "mac"):
            setattr(response, name, getattr(self._reply, name))
        return response


_last_nonce = 0


def sign_request(keys: FleetKeys, service: str, request: Any, run_id: str, expires_ns: int) -> Any:
    """Bind ``request`` to ``run_id`` and a deadline (wall-clock ns), give it a fresh nonce (above
    this process's last) and its MAC for ``service``."""
    global _last_nonce
    request.run_id, request.expires_ns = run_id, expires_ns
    _last_nonce = request.nonce = max(sequence_start(), _last_nonce + 1)
    request.mac = mac(keys.swap, request_bytes(service, request))
    return request


def sign_reply(keys: FleetKeys, service: str, request: Any, response: Any) -> Any:
    response.nonce = request.nonce
    response.mac = mac(keys.swap_reply, reply_bytes(service, request.mac, response))
    return response


def reply_is_authentic(keys: FleetKeys, service: str, request: Any, response: Any) -> bool:
    """Whether ``response`` was signed by a holder of the fleet key, for this very request."""
    return (response.nonce == request.nonce and bool(len(response.mac))
            and verify(keys.swap_reply, reply_bytes(service, request.mac, response), response.mac))


def deadline_ns(seconds: float) -> int:
    """The wall-clock deadline ``seconds`` from now, as requests carry it."""
    return time.time_ns() + int(seconds * 1e9)


class RejectionLog:
    """Counts rejected messages by (sender, reason) and says when to log: the first of each kind,
    then at most once per ``every_s`` per kind, with the running total, so that a flood under
    attack costs a few log lines, not one per message."""

    def __init__(self, every_s: float = 5.0):
        self.every_s = every_s
        self.totals: dict[tuple[Any, str], int] = {}
        self._logged: dict[tuple[Any, str], tuple[float, int]] = {}

    def note(self, sender: Any, reason: str, now: float) -> str | None:
        """Count one; returns the line to log now, or None."""
        key = (sender, reason)
        total = self.totals[key] = self.totals.get(key, 0) + 1
        last = self._logged.get(key)
        if last is not None and now - last[0] < self.every_s:
            return None
        since = total - (last[1] if last else 0)
        self._logged[key] = (now, total)
        if last is None:
            return f"{sender}: rejected a message ({reason}); more are counted, logged at most every {self.every_s:g} s"
        return f"{sender}: {since} more rejected ({reason}) in {now - last[0]:.0f} s, {total} in all"

    def by_reason(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for (_, reason), n in self.totals.items():
            out[reason] = out.get(reason, 0) + n
        return out


def sequence_start() -> int:
    """Where a sender's sequence numbers start: microseconds since the epoch, so that a restarted
    sender continues above every number it used before."""
    return time.time_ns() // 1000
