"""Shared test harness: isolated ROS domains, temp ROS logs, process bookkeeping, SHM cleanup.

Every ROS test takes the ``ros_env`` fixture: it reserves a ROS_DOMAIN_ID no other test (in this
or a concurrent pytest run) holds, points ROS_LOG_DIR at a temp dir, prepares loopback-only
discovery through ``fleet_contract.rosenv`` and, at teardown, stops every process the test started by
its PID (``spawn``), fails the test if any of them (or their children) is still alive, and removes
the Fast DDS shared-memory files left by dead participants.
"""

from __future__ import annotations

import fcntl
import os
import subprocess
import time
from pathlib import Path

import pytest

from fleet_contract import rosenv
from fleet_launch import processes

DOMAIN_LOCK_DIR = Path("/tmp/avfleet-test-domains")
# Domains 0-99 are left to users; tests take 100-232.
TEST_DOMAINS = range(100, rosenv.MAX_DOMAIN_ID + 1)


def _reserve_domain():
    DOMAIN_LOCK_DIR.mkdir(exist_ok=True)
    for domain in TEST_DOMAINS:
        f = open(DOMAIN_LOCK_DIR / f"{domain}.lock", "w")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            continue
        return domain, f
    raise RuntimeError("every test ROS domain is taken")


def session_members(sids: set[int]) -> list[int]:
    """PIDs of live, non-zombie processes in any of the given sessions."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        state, sid = fields[0], int(fields[3])
        if sid in sids and state != "Z":
            found.append(int(entry.name))
    return found


class Spawner:
    """Starts ``python -m module`` children in their own sessions and stops them all by PID."""

    def __init__(self, env: dict[str, str], log_dir: Path):
        self.env = env
        self.log_dir = log_dir
        self.procs: list[subprocess.Popen] = []

    def __call__(self, module: str, *args: str, env: dict | None = None, name: str | None = None):
        name = name or f"{module.rsplit('.', 1)[-1]}-{len(self.procs)}"
        log = open(self.log_dir / f"{name}.log", "w")
        proc = processes.start_python(module, args, env=env or self.env, stdout=log,
                                      stderr=subprocess.STDOUT)
        proc.log_path = self.log_dir / f"{name}.log"
        self.procs.append(proc)
        return proc

    def stop_all(self) -> list[int]:
        for p in self.procs:
            processes.stop(p)
        deadline = time.monotonic() + 5
        left = session_members({p.pid for p in self.procs})
        while left and time.monotonic() < deadline:
            time.sleep(0.1)
            left = session_members({p.pid for p in self.procs})
        return left


def pytest_collection_modifyitems(items):
    """Under pytest-xdist (`make test` runs two workers, `--dist loadgroup`), the tests that start a
    Ray head run in one worker, one after another: two heads at once would contend for Ray's fixed
    agent ports."""
    for item in items:
        if "ray_head" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("ray"))


@pytest.fixture
def ros_env(tmp_path, monkeypatch):
    """A prepared ROS environment (also applied to os.environ) on a domain of its own."""
    domain, lock = _reserve_domain()
    log_dir = tmp_path / "ros_log"
    for var in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOCALHOST_ONLY", "FASTRTPS_DEFAULT_PROFILES_FILE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_LOG_DIR", str(log_dir))
    rosenv.prepare()
    try:
        yield dict(os.environ)
    finally:
        rosenv.clean_shm()
        lock.close()


@pytest.fixture
def spawn(ros_env, tmp_path):
    """Start child processes with the test's ROS env; all are stopped and checked at teardown."""
    spawner = Spawner(ros_env, tmp_path)
    yield spawner
    left = spawner.stop_all()
    assert not left, f"processes left running after the test: {left}"


@pytest.fixture
def fleet_key(tmp_path):
    """A fleet key file (mode 0600) for hand-started fleet parts, and its derived keys."""
    from types import SimpleNamespace

    from fleet_contract import auth

    path = auth.write_key_file(tmp_path / "fleet.key")
    return SimpleNamespace(path=str(path), keys=auth.FleetKeys.from_file(path))


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    """A scenario cache of the test session's own (AVFLEET_CACHE_DIR), for the modules that build
    networks and check what lands in the cache."""
    with pytest.MonkeyPatch.context() as mp:
        path = tmp_path_factory.getbasetemp() / "avfleet-cache"
        mp.setenv("AVFLEET_CACHE_DIR", str(path))
        yield path
