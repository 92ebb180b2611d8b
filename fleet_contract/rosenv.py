"""The one place that prepares the ROS 2 environment for every avfleet entry point.

Every process that starts rclpy (the CLI, the bridge, each controller, the tests) calls
``prepare()`` before ``rclpy.init``. It guarantees loopback-only traffic and sockets: a user's own
Fast DDS profile and ``ROS_AUTOMATIC_DISCOVERY_RANGE=OFF`` are kept; everything else, including
``LOCALHOST``, gets avfleet's shipped Fast DDS profile, which binds discovery and data to
127.0.0.1 and shared memory and has room for 120 participants per domain. (rmw_fastrtps's own
LOCALHOST mode limits discovery to this host but still binds its sockets on 0.0.0.0 and the
machine's outside address, and stops at 32 participants.)
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rclpy.context import Context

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


def prepare(
    environ: dict | None = None,
    *,
    domain_id: int | None = None,
    log_dir: str | os.PathLike | None = None,
) -> RosSettings:
    """Make ``environ`` (default ``os.environ``) safe and complete for rclpy, in place.

    ``domain_id`` and ``log_dir`` are the product's choice (e.g. a command-line option); a value
    the user already set in the environment wins over them.
    """
    env = os.environ if environ is None else environ
    notes: list[str] = []

    env.setdefault("RMW_IMPLEMENTATION", RMW)
    if env["RMW_IMPLEMENTATION"] != RMW:
        raise RosEnvError(
            f"RMW_IMPLEMENTATION={env['RMW_IMPLEMENTATION']!r}: only {RMW} is installed"
        )

    requested = env.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "").strip().upper()
    if not requested and env.get("ROS_LOCALHOST_ONLY") == "1":
        requested = "LOCALHOST"  # the pre-Jazzy spelling of the same request
    user_profile = env.get("FASTRTPS_DEFAULT_PROFILES_FILE")

    if requested == "OFF" or (requested == "LOCALHOST" and user_profile):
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


def udp_sockets(pid: int) -> list[tuple[str, int]]:
    """(local address as /proc/net/udp writes it, port) of every UDP socket process ``pid`` holds."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for table in ("udp", "udp6"):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            cols = line.split()
            if cols[9] in inodes:
                addr, port = cols[1].split(":")
                found.append((addr, int(port, 16)))
    return found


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
