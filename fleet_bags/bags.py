"""Writing and reading a fleet's rosbag2 bag: `metadata.yaml` plus MCAP storage, as `ros2 bag info`,
`ros2 bag play` and Foxglove read it, through the rosbags library (pure Python, no ROS).

The recorder stores each message's serialized bytes as they arrived (CDR, what DDS carried), so
the bag holds exactly what the fleet's topics carried, forgeries included; the run's facts that
are not messages (scenario, seeds, namespace, swaps) go into the bag's custom data as JSON under
``avfleet.run``.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator
from functools import cache
from pathlib import Path
from typing import Any

MSG_DIR = Path(__file__).resolve().parents[1] / "msgs_schema" / "msg"
RUN_KEY = "avfleet.run"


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

    def add_topic(self, topic: str, msgtype: str) -> None:
        self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=typestore())

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        self._writer.write(self._connections[topic], stamp_ns, data)
        self.counts[topic] += 1

    def close(self, run: dict) -> None:
        self._writer.set_custom_data(RUN_KEY, json.dumps(run))
        self._writer.close()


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
