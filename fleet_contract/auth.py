"""Message authentication for the fleet: keys, key files and the MAC of every message.

The ROS domain is shared with strangers and the wheels' Fast DDS has no DDS-Security plugins, so
the fleet authenticates at the application level. One secret per fleet (the *fleet key*, 32 random
bytes) sits in a key file only its owner can read. Every part derives its keys from it with
HMAC-SHA256 under a label:

    slot k's commands          HMAC(fleet key, "avfleet-v1/slot/<k>")
    the bridge's messages      HMAC(fleet key, "avfleet-v1/bridge")     (observations, rosters)
    load-policy requests       HMAC(fleet key, "avfleet-v1/swap")

A message's MAC is HMAC-SHA256 under its key of a canonical encoding of every field but the MAC
itself, prefixed with the message kind, so a MAC of one kind or slot never verifies as another.
Replays are refused by the receivers: commands and requests carry a sequence number that must grow;
observations and rosters belong to one step, and a step already answered is dropped.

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
    """The keys one fleet key gives: per slot, the bridge's, and the swap requests'."""

    def __init__(self, fleet_key: bytes):
        if len(fleet_key) != KEY_BYTES:
            raise AuthError(f"a fleet key is {KEY_BYTES} bytes, not {len(fleet_key)}")
        self._fleet_key = fleet_key
        self.bridge = derive(fleet_key, "bridge")
        self.swap = derive(fleet_key, "swap")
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


def request_bytes(service: str, r: Any) -> bytes:
    """A load-policy request, bound to the fully qualified service it is sent to."""
    return b"".join((b"LoadPolicy\0", _str(service), _str(r.path), struct.pack(">qQ", r.at_step, r.nonce)))


def mac(key: bytes, data: bytes) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()


def verify(key: bytes, data: bytes, tag: Any) -> bool:
    """Whether ``tag`` (bytes or a uint8 sequence) is the MAC of ``data``; constant time."""
    return hmac.compare_digest(mac(key, data), bytes(tag))



class RequestGate:
    """Which load-policy requests a service may act on: a valid MAC under the swap key, for this
    service, with a nonce above every one it accepted before."""

    def __init__(self, keys: FleetKeys):
        self.keys = keys
        self.last_nonce = -1

    def check(self, service: str, request: Any) -> str | None:
        """None when the request is authentic and fresh, else the reason it is refused."""
        if not len(request.mac):
            return "unauthenticated"
        if not verify(self.keys.swap, request_bytes(service, request), request.mac):
            return "forged"
        if request.nonce <= self.last_nonce:
            return "replayed"
        self.last_nonce = request.nonce
        return None


_last_nonce = 0


def sign_request(keys: FleetKeys, service: str, request: Any) -> Any:
    """Give ``request`` a fresh nonce (above this process's last) and its MAC for ``service``."""
    global _last_nonce
    _last_nonce = request.nonce = max(sequence_start(), _last_nonce + 1)
    request.mac = mac(keys.swap, request_bytes(service, request))
    return request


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
