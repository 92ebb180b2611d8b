"""The one place that prepares the ROS 2 environment for every avfleet entry point.

Every process that starts rclpy (the CLI, the bridge, each controller, the tests) calls
``prepare()`` before ``rclpy.init``. It guarantees loopback-only traffic and sockets: a user's own
Fast DDS profile and ``ROS_AUTOMATIC_DISCOVERY_RANGE=OFF`` are kept; everything else, including
``LOCALHOST``, gets avfleet's shipped Fast DDS profile, which binds discovery and data to
127.0.0.1 and shared memory and has room for 120 participants per domain. (rmw_fastrtps's own
LOCALHOST mode limits discovery to this host but still binds its sockets on 0.0.0.0 and the
machine's outside address, and stops at 32 participants.)

A fleet across hosts names every host's address on its private network (``peers``, the
``--peers`` option): the shipped profile is then rewritten for that network (``private_profile``):
UDP on this host's own address among them, discovery by unicast to the listed peers, no
multicast and no shared memory.
"""

from __future__ import annotations

import hashlib
import ipaddress
import os
import signal
import socket
import sys
import tempfile
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rclpy.context import Context
    from rclpy.executors import Executor

PROFILE_PATH = Path(__file__).with_name("fastdds_loopback.xml")
RMW = "rmw_fastrtps_cpp"
MAX_DOMAIN_ID = 232
LOOPBACK_HEX = "0100007F"  # 127.0.0.1 as /proc/net/udp writes it


class RosEnvError(ValueError):
    """A ROS setting that avfleet cannot run with."""


@dataclass(frozen=True)
class RosSettings:
    discovery: str  # human-readable description of how discovery is confined
    discovery_range: str
    profile: str | None
    domain_id: int
    log_dir: str
    rmw: str
    notes: tuple[str, ...] = ()


def default_log_dir(environ: Mapping[str, str] = os.environ) -> Path:
    state = environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(state) / "avfleet" / "ros_log"


def local_address(peers: tuple[str, ...]) -> str:
    """The one address of ``peers`` that belongs to this host (network namespace): the one a UDP
    socket can bind to."""
    mine = []
    for addr in peers:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind((addr, 0))
            except OSError:
                continue
        mine.append(addr)
    if len(mine) != 1:
        found = "none" if not mine else ", ".join(mine)
        raise RosEnvError(f"--peers must hold exactly one address of this host; it holds {found} "
                          f"(of {', '.join(peers)})")
    return mine[0]


def private_profile(peers: tuple[str, ...], directory: str | os.PathLike | None = None) -> tuple[Path, str]:
    """The shipped profile rewritten for a private network of ``peers`` (every host's address):
    UDPv4 only, bound to this host's address, discovery sent by unicast to every peer. Written to
    ``directory`` (default the temp dir) under a name its content decides; returns (path, own address)."""
    import xml.etree.ElementTree as ET

    own = local_address(peers)
    ns = "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"
    q = lambda tag: f"{{{ns}}}{tag}"  # noqa: E731
    ET.register_namespace("", ns)
    tree = ET.parse(PROFILE_PATH)
    root = tree.getroot()
    descriptors = root.find(f"{q('profiles')}/{q('transport_descriptors')}")
    for d in list(descriptors):
        if d.find(q("type")).text != "UDPv4":
            descriptors.remove(d)  # shared memory stays on one host
    (udp,) = descriptors
    udp.find(q("transport_id")).text = "udp_private"
    udp.find(f"{q('interfaceWhiteList')}/{q('address')}").text = own
    participant = root.find(f"{q('profiles')}/{q('participant')}")
    participant.set("profile_name", "private_network")
    rtps = participant.find(q("rtps"))
    transports = rtps.find(q("userTransports"))
    for t in list(transports):
        transports.remove(t)
    ET.SubElement(transports, q("transport_id")).text = "udp_private"
    builtin = rtps.find(q("builtin"))
    builtin.find(f"{q('metatrafficUnicastLocatorList')}/{q('locator')}/{q('udpv4')}/{q('address')}").text = own
    initial = builtin.find(q("initialPeersList"))
    for loc in list(initial):
        initial.remove(loc)
    for addr in peers:
        loc = ET.SubElement(initial, q("locator"))
        ET.SubElement(ET.SubElement(loc, q("udpv4")), q("address")).text = addr
    text = ET.tostring(root, encoding="unicode")
    name = f"avfleet-dds-private-{hashlib.sha256(text.encode()).hexdigest()[:16]}.xml"
    path = Path(directory or tempfile.gettempdir()) / name
    if not path.exists():
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text('<?xml version="1.0" encoding="UTF-8" ?>\n'
                       f"<!-- avfleet, peers {','.join(peers)}: written by fleet_contract.rosenv.private_profile "
                       f"from {PROFILE_PATH.name}; UDPv4 on {own} only, unicast discovery to the peers -->\n"
                       + text + "\n")
        tmp.replace(path)
    return path, own


def parse_peers(text: str) -> tuple[str, ...]:
    """'10.0.0.1,10.0.0.2' -> ('10.0.0.1', '10.0.0.2'): unicast IPv4 addresses, not loopback, no repeats."""
    peers = tuple(a.strip() for a in text.split(",") if a.strip())
    for a in peers:
        try:
            ip = ipaddress.IPv4Address(a)
        except ValueError:
            raise RosEnvError(f"{a!r} is not an IPv4 address") from None
        if ip.is_loopback or ip.is_multicast or ip.is_unspecified:
            raise RosEnvError(f"{a} is not a host's unicast address on a network "
                              "(a fleet on one host needs no --peers)")
    if len(peers) < 2 or len(set(peers)) != len(peers):
        raise RosEnvError(f"give every host's address once, at least two; got {text!r}")
    return peers


def prepare(
    environ: dict | None = None,
    *,
    domain_id: int | None = None,
    log_dir: str | os.PathLike | None = None,
    peers: tuple[str, ...] | None = None,
) -> RosSettings:
    """Make ``environ`` (default ``os.environ``) safe and complete for rclpy, in place.

    ``domain_id`` and ``log_dir`` are the product's choice (e.g. a command-line option); a value
    the user already set in the environment wins over them. ``peers``: the fleet runs across the
    hosts of a private network with these addresses (``private_profile``); it wins over any
    profile or discovery range in the environment.
    """
    env = os.environ if environ is None else environ
    notes: list[str] = []
    if peers:
        path, own = private_profile(peers)
        if env.get("FASTRTPS_DEFAULT_PROFILES_FILE") not in (None, str(PROFILE_PATH), str(path)):
            notes.append(f"--peers replaces the Fast DDS profile {env['FASTRTPS_DEFAULT_PROFILES_FILE']}")
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(path)
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
        env.pop("ROS_LOCALHOST_ONLY", None)

    env.setdefault("RMW_IMPLEMENTATION", RMW)
    if env["RMW_IMPLEMENTATION"] != RMW:
        raise RosEnvError(
            f"RMW_IMPLEMENTATION={env['RMW_IMPLEMENTATION']!r}: only {RMW} is installed"
        )

    requested = env.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "").strip().upper()
    if not requested and env.get("ROS_LOCALHOST_ONLY") == "1":
        requested = "LOCALHOST"  # the pre-Jazzy spelling of the same request
    user_profile = env.get("FASTRTPS_DEFAULT_PROFILES_FILE")

    if peers:
        profile = env["FASTRTPS_DEFAULT_PROFILES_FILE"]
        discovery = (f"private network: UDP on {own}, unicast discovery to {', '.join(peers)}; "
                     "no multicast, no shared memory")
    elif requested == "OFF" or (requested == "LOCALHOST" and user_profile):
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = requested
        profile = user_profile
        discovery = f"ROS_AUTOMATIC_DISCOVERY_RANGE={requested} (user setting)"
    elif user_profile and requested in ("", "SYSTEM_DEFAULT"):
        # The user's own Fast DDS profile: SYSTEM_DEFAULT makes rmw_fastrtps keep its settings.
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
        profile = user_profile
        discovery = f"user's Fast DDS profile {user_profile}"
    else:
        if requested == "LOCALHOST":
            # Not a note: the profile gives what LOCALHOST asks for, with loopback-only sockets.
            env.pop("ROS_LOCALHOST_ONLY", None)
        elif requested:
            notes.append(
                f"ROS_AUTOMATIC_DISCOVERY_RANGE={requested} would leave loopback; "
                "replaced by avfleet's loopback-only Fast DDS profile"
            )
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(PROFILE_PATH)
        profile = str(PROFILE_PATH)
        discovery = "avfleet Fast DDS profile: 127.0.0.1 + shared memory, 120 participants"

    if "ROS_DOMAIN_ID" not in env:
        env["ROS_DOMAIN_ID"] = str(0 if domain_id is None else domain_id)
    try:
        domain = int(env["ROS_DOMAIN_ID"])
    except ValueError:
        raise RosEnvError(f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']!r} is not an integer") from None
    if not 0 <= domain <= MAX_DOMAIN_ID:
        raise RosEnvError(f"ROS_DOMAIN_ID={domain} is outside 0..{MAX_DOMAIN_ID}")

    if "ROS_LOG_DIR" not in env:
        env["ROS_LOG_DIR"] = str(log_dir if log_dir is not None else default_log_dir(env))
    Path(env["ROS_LOG_DIR"]).mkdir(parents=True, exist_ok=True)

    for note in notes:
        print(f"avfleet: {note}", file=sys.stderr)
    return RosSettings(
        discovery=discovery,
        discovery_range=env["ROS_AUTOMATIC_DISCOVERY_RANGE"],
        profile=profile,
        domain_id=domain,
        log_dir=env["ROS_LOG_DIR"],
        rmw=env["RMW_IMPLEMENTATION"],
        notes=tuple(notes),
    )


def sockets(pid: int, tables: tuple[str, ...] = ("tcp", "tcp6", "udp", "udp6")) -> list[tuple[str, str, str, str]]:
    """(table, local, remote, state) of every socket of ``tables`` that process ``pid`` holds,
    addresses as /proc/net writes them."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for table in tables:
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            cols = line.split()
            if cols[9] in inodes:
                found.append((table, cols[1], cols[2], cols[3]))
    return found


def udp_sockets(pid: int) -> list[tuple[str, int]]:
    """(local address as /proc/net/udp writes it, port) of every UDP socket process ``pid`` holds."""
    return [(local.split(":")[0], int(local.split(":")[1], 16)) for _, local, _, _ in sockets(pid, ("udp", "udp6"))]


def dotted(addr_hex: str) -> str:
    """'0100007F' -> '127.0.0.1' (IPv4 as /proc/net/udp writes it; IPv6 stays hex)."""
    if len(addr_hex) != 8:
        return addr_hex
    return ".".join(str(int(addr_hex[i:i + 2], 16)) for i in (6, 4, 2, 0))


def child_env(**overrides: str) -> dict[str, str]:
    """An environment for a child process of this venv: prepared, plus ``overrides``."""
    env = dict(os.environ)
    env.update(overrides)
    prepare(env)
    return env


# A port file younger than this may belong to a participant that is starting and has not mapped it yet.
SHM_SETTLE_S = 2.0


def clean_shm(shm_dir: str = "/dev/shm", settle: bool = False) -> None:
    """Remove Fast DDS shared-memory files whose owners are gone (live ones are untouched).

    A participant killed with SIGKILL leaves its /dev/shm/fastrtps_* files behind. `fastdds shm
    clean` removes the segments and ports that still have their lock file; port files it leaves
    without one are removed here when no process has them mapped and they are older than
    ``SHM_SETTLE_S``. ``settle``: also wait for the younger unmapped ones to age and remove them
    (for a launcher whose children have all exited)."""
    import subprocess
    import time

    fastdds = Path(sys.executable).with_name("fastdds")
    subprocess.run([str(fastdds), "shm", "clean"], stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, check=False, timeout=30)
    root = Path(shm_dir)
    while True:
        orphans = [f for f in root.glob("fastrtps_port*")
                   if not f.name.endswith("_el") and not (root / f"{f.name}_el").exists()]
        mapped = _mapped_shm() if orphans else set()
        unmapped = [f for f in orphans if str(f) not in mapped]
        young = 0.0
        for f in unmapped:
            try:
                age = time.time() - f.stat().st_mtime
            except FileNotFoundError:
                continue
            if age > SHM_SETTLE_S:
                for path in (f, root / f"sem.{f.name}_mutex"):
                    path.unlink(missing_ok=True)
            else:
                young = max(young, SHM_SETTLE_S - age)
        if not (settle and young):
            return
        time.sleep(young + 0.05)


def _mapped_shm() -> set[str]:
    """The /dev/shm files some live process has mapped."""
    mapped = set()
    for maps in Path("/proc").glob("[0-9]*/maps"):
        try:
            mapped.update(line.rsplit(" ", 1)[-1].strip() for line in maps.read_text().splitlines()
                          if "fastrtps" in line)
        except OSError:
            continue
    return mapped


def init(args: list[str] | None = None, **prepare_kwargs) -> Context:
    """Prepare the environment, then ``rclpy.init``; returns the rclpy Context."""
    prepare(**prepare_kwargs)
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    context = Context()
    # rclpy installs its SIGINT/SIGTERM handlers only for the default context unless asked;
    # they turn a signal into a clean shutdown (ExternalShutdownException in spin).
    rclpy.init(args=args, context=context, signal_handler_options=SignalHandlerOptions.ALL)
    # A closed terminal (SIGHUP) stops a node as cleanly as Ctrl-C does.
    signal.signal(signal.SIGHUP, lambda *_: os.kill(os.getpid(), signal.SIGINT))
    return context


_stop_signalled = threading.Event()


def defer_stop_signals() -> None:
    """SIGINT and SIGTERM (and SIGHUP, which init() makes a SIGINT) only note that a stop was asked
    for; ``spin_once`` raises KeyboardInterrupt for it, between callbacks.

    For a process that spins rclpy's EventsExecutor. Otherwise Python raises KeyboardInterrupt
    wherever the main thread is, often inside a subscription callback, which the executor runs from
    C++: it logs the interrupt as a FATAL callback exception and, on a busy machine, re-raises it
    as a RuntimeError ("Unable to convert call argument '0' to Python object"), a traceback on a
    clean stop. Call it after creating the executor: the executor installs handlers of its own."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: _stop_signalled.set())


def spin_once(executor: Executor, timeout_sec: float) -> None:
    """``executor.spin_once``, then KeyboardInterrupt if a stop signal came (``defer_stop_signals``)."""
    executor.spin_once(timeout_sec=timeout_sec)
    if _stop_signalled.is_set():
        raise KeyboardInterrupt
