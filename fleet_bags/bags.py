"""Writing and reading a fleet's rosbag2 bag: `metadata.yaml` plus MCAP storage, as `ros2 bag info`,
`ros2 bag play` and Foxglove read it, through the rosbags library (pure Python, no ROS).

The recorder stores each message's serialized bytes as they arrived (CDR, what DDS carried), so
the bag holds exactly what the fleet's topics carried, forgeries included; the run's facts that
are not messages (scenario, seeds, namespace, swaps) go into the bag's custom data as JSON under
``avfleet.run``. The metadata says what ``ros2 bag record`` of ROS 2 Jazzy writes: ``ros_distro``
jazzy, and each topic's offered QoS as the ROS graph reports a publisher's (``offered_qos``).
"""

from __future__ import annotations

import json
import re
from collections import Counter
from collections.abc import Iterator
from functools import cache
from pathlib import Path
from typing import Any

MSG_DIR = Path(__file__).resolve().parents[1] / "msgs_schema" / "msg"
RUN_KEY = "avfleet.run"
# The distro whose message types the bag holds (``typestore``); rosbags itself writes its own name.
ROS_DISTRO = "jazzy"
# rosbag2's spelling of an infinite duration (RMW_DURATION_INFINITE) in offered_qos_profiles.
_INFINITE = (9223372036, 854775807)


class BagError(ValueError):
    """A folder that is not a readable avfleet bag."""


@cache
def typestore() -> Any:
    """ROS 2 Jazzy's message types plus av_msgs, from the interface package's .msg files."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict = {}
    for f in sorted(MSG_DIR.glob("*.msg")):
        types.update(get_types_from_msg(f.read_text(), f"av_msgs/msg/{f.stem}"))
    store.register(types)
    return store


class BagWriter:
    """A bag being written: ``add_topic`` once per topic, ``write`` per message, ``close`` with the
    run's facts."""

    def __init__(self, path: str | Path):
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"{self.path}: exists; a bag is never overwritten")
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._connections: dict[str, Any] = {}
        self.counts: Counter = Counter()

    def add_topic(self, topic: str, msgtype: str, qos: Any) -> None:
        """``qos``: the rclpy QoSProfile the topic's publisher offers."""
        self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=typestore(),
                                                               offered_qos_profiles=[offered_qos(qos)])

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        self._writer.write(self._connections[topic], stamp_ns, data)
        self.counts[topic] += 1

    def close(self, run: dict) -> None:
        self._writer.set_custom_data(RUN_KEY, json.dumps(run))
        # The writer has no setting for the distro: it is put in both copies of the metadata, the
        # one the MCAP file embeds (written by the storage's close) and metadata.yaml.
        storage_close = self._writer.storage.close
        self._writer.storage.close = lambda version, text: storage_close(version, _with_distro(text))
        self._writer.close()
        meta = self.path / "metadata.yaml"
        meta.write_text(_with_distro(meta.read_text()))


def _with_distro(metadata: str) -> str:
    text, n = re.subn(r"^(\s*ros_distro:) rosbags$", rf"\1 {ROS_DISTRO}", metadata, flags=re.MULTILINE)
    if n != 1:
        raise BagError("the rosbags writer no longer writes 'ros_distro: rosbags'; see fleet_bags._with_distro")
    return text


def offered_qos(profile: Any) -> Any:
    """An rclpy QoSProfile as ``ros2 bag record`` stores a publisher's offered QoS: what the ROS graph
    reports of it (``get_publishers_info_by_topic``), so history unknown and depth 0 (discovery
    does not carry them) and an unset duration infinite."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    def duration(d: Any) -> QosTime:
        ns = d.nanoseconds
        return QosTime(*_INFINITE) if ns == 0 else QosTime(ns // 10**9, ns % 10**9)

    liveliness = profile.liveliness.name
    return Qos(QosHistory.UNKNOWN, 0, QosReliability[profile.reliability.name],
               QosDurability[profile.durability.name], duration(profile.deadline), duration(profile.lifespan),
               QosLiveliness.AUTOMATIC if liveliness == "SYSTEM_DEFAULT" else QosLiveliness[liveliness],
               duration(profile.liveliness_lease_duration), profile.avoid_ros_namespace_conventions)


def _reader(path: str | Path):
    from rosbags.rosbag2 import Reader

    p = Path(path)
    if not (p / "metadata.yaml").is_file():
        raise BagError(f"{p}: not a rosbag2 bag (no metadata.yaml)")
    return Reader(p)


def read_run(path: str | Path) -> dict:
    """The run's facts the recorder stored (scenario config, seeds, namespace, swaps)."""
    import yaml

    meta = yaml.safe_load((Path(path) / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    custom = meta.get("custom_data") or {}
    if RUN_KEY not in custom:
        raise BagError(f"{path}: not recorded by avfleet (no {RUN_KEY} in metadata.yaml)")
    return json.loads(custom[RUN_KEY])


def raw_messages(path: str | Path, topics: set[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
    """(topic, receive time in ns, the message's serialized bytes) in recorded order."""
    with _reader(path) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, stamp, raw in reader.messages(connections=conns):
            yield conn.topic, stamp, bytes(raw)


def read_messages(path: str | Path, topics: set[str] | None = None) -> Iterator[tuple[str, int, Any]]:
    """(topic, receive time in ns, deserialized message) in recorded order."""
    store = typestore()
    with _reader(path) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
    for topic, stamp, raw in raw_messages(path, topics):
        yield topic, stamp, store.deserialize_cdr(raw, types[topic])


def bag_info(path: str | Path) -> dict:
    """Topics (type, count, rate), duration, episodes and the policies that sent commands."""
    with _reader(path) as reader:
        duration_s = reader.duration / 1e9
        topics = {c.topic: {"type": c.msgtype, "count": c.msgcount,
                            "rate_hz": c.msgcount / duration_s if duration_s > 0 else None}
                  for c in reader.connections}
    episodes: set[int] = set()
    policies: Counter = Counter()
    for topic, _, msg in read_messages(path, {t for t, v in topics.items()
                                               if v["type"] in ("av_msgs/msg/FleetRoster", "av_msgs/msg/AccelCmd")}):
        if topics[topic]["type"] == "av_msgs/msg/FleetRoster":
            episodes.add(int(msg.episode))
        else:
            policies[msg.policy_hash] += 1
    return {"path": str(path), "duration_s": duration_s, "messages": sum(t["count"] for t in topics.values()),
            "topics": topics, "episodes": sorted(episodes), "policies": dict(policies), "run": read_run(path)}
