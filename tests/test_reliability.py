"""Faults injected into a running fleet (real processes): it heals, stops cleanly on any signal, and
says why when it cannot go on. docs/RELIABILITY.md lists each case with its outcome."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from fleet_util import AVFLEET, make_policy
from test_fleet import _wait_for

from fleet_contract import rosenv
from fleet_launch import processes

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    return make_policy(tmp_path_factory.mktemp("policy") / "strong_random")


def _shm_files() -> set[str]:
    return {p.name for p in Path("/dev/shm").glob("fastrtps_*")} | {p.name for p in Path("/dev/shm").glob("sem.fastrtps_*")}


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


class Launch:
    """`avfleet run` in its own session; ``close`` makes sure nothing it started outlives the test."""

    def __init__(self, env, out: Path, *args: str):
        self.out = out
        self.proc = subprocess.Popen([str(AVFLEET), "run", "--out", str(out), *args], env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)

    def ready(self) -> dict:
        _wait_for(self.out / "bridge.log", "fleet ready", 120, self.proc)
        _wait_for(self.out / "pids.json", '"bridge"', 30, self.proc)
        return json.loads((self.out / "pids.json").read_text())

    def wait(self, timeout: float) -> tuple[int, str]:
        _, err = self.proc.communicate(timeout=timeout)
        return self.proc.returncode, err.decode()

    def close(self):
        if self.proc.poll() is None:
            processes.stop(self.proc, grace_s=20)


def _no_leftovers(pids: dict, shm_before: set[str]) -> None:
    children = [pids["bridge"], *pids["agents"].values()]
    assert not [p for p in children if _alive(p)], "children left running"
    left = _shm_files() - shm_before - _in_use()
    assert not left, f"shared-memory files left: {sorted(left)[:5]}"


def _in_use() -> set[str]:
    """Fast DDS files that live processes have mapped (another test's fleet, on this shared machine),
    with their lock files and mutexes."""
    mapped = {Path(m).name for m in rosenv._mapped_shm()}
    return {p.name for p in Path("/dev/shm").glob("*fastrtps_*")
            if p.name.removeprefix("sem.").removesuffix("_mutex").removesuffix("_el") in mapped}


# A paced lockstep (at most 40x real time, merge2's 1 s control step): an episode of HORIZON steps
# lasts at least HORIZON / 40 s on a fast machine, longer on a slow one, with lockstep's results.
PACED = ("--real-time-factor", "40")


def test_a_killed_controller_is_replaced_and_its_slot_returns(ros_env, tmp_path, policy_dir):
    shm_before = _shm_files()
    # 750 steps: at least 18.75 s, against the restart's 0.5 s back-off plus a fork and DDS discovery
    run = Launch(ros_env, tmp_path / "run", "--scenario", "merge2", "--horizon", "750", "--pool", "6",
                 "--policy", str(policy_dir), *PACED)
    try:
        pids = run.ready()
        time.sleep(1.0)  # slot 0 drives a while first (about 40 steps; the episode is paced)
        os.kill(pids["agents"]["0"], signal.SIGKILL)
        code, err = run.wait(timeout=240)
    finally:
        run.close()
    assert code == 0, err[-3000:]
    assert "controller 0 exited with code -9" in err and "controller 0 restarted" in err
    res = json.loads((tmp_path / "run" / "results.json").read_text())
    (restart,) = res["controller_restarts"]
    assert restart["slots"] == "0" and restart["exit_code"] == -9 and restart["restarted_wall"] > restart["died_wall"]
    events = json.loads((tmp_path / "run" / "bridge" / "bridge.json").read_text())["slot_events"]
    assert [(e["slot"], e["event"]) for e in events] == [(0, "out"), (0, "back")]
    out, back = events
    assert back["step"] > out["step"] and back["wall"] - restart["died_wall"] >= 0.5  # the first back-off
    (ep,) = res["episodes"]
    # the slot left the pool at once: no deadline was waited out for it, step after step
    assert res["commands_missing"] <= 2, res["commands_missing"]
    assert (tmp_path / "run" / "agent_0.restart1.log").exists()
    # the new controller drove again: slot 0 sent commands after it came back
    spans = [p for p in ep["policies"] if 0 in p["slots"]]
    assert spans and spans[-1]["last_step"] > back["step"]
    pids = json.loads((tmp_path / "run" / "pids.json").read_text())
    _no_leftovers(pids, shm_before)


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129), (signal.SIGINT, 130)])
def test_any_stop_signal_stops_everything_within_10_s(ros_env, tmp_path, policy_dir, sig, code):
    shm_before = _shm_files()
    run = Launch(ros_env, tmp_path / "run", "--scenario", "merge2", "--pool", "8", "--policy", str(policy_dir),
                 *PACED)  # still running when the signal comes, on any machine
    try:
        pids = run.ready()
        t0 = time.monotonic()
        run.proc.send_signal(sig)
        got, err = run.wait(timeout=60)
        took = time.monotonic() - t0
    finally:
        run.close()
    assert got == code, err[-2000:]
    assert took < 10, took
    assert "Traceback" not in err
    name = signal.Signals(sig).name
    assert (f"got {name}" in err) if sig != signal.SIGINT else ("interrupted" in err)
    _no_leftovers(pids, shm_before)
    # a clean stop in every process: no traceback, and no interrupt inside a callback (which the
    # EventsExecutor logs as a FATAL callback exception, or turns into a RuntimeError)
    logs = sorted((tmp_path / "run").glob("*.log"))
    assert len(logs) >= 9  # the bridge and 8 controllers
    for log in logs:
        text = log.read_text()
        assert "Traceback" not in text and "[FATAL]" not in text, f"{log.name}: {text[-2000:]}"


def _gone_within(paths_and_pids: tuple[list[Path], list[int]], timeout_s: float) -> float | None:
    """Seconds until every path and process is gone (polled), or None if some still are after ``timeout_s``."""
    paths, pids = paths_and_pids
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if not any(p.exists() for p in paths) and not any(_alive(pid) for pid in pids):
            return time.monotonic() - t0
        time.sleep(0.02)
    return None


def _key_file(pid: int) -> Path:
    """The --key-file a running process was given, from its command line."""
    argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
    return Path(argv[argv.index("--key-file") + 1])


def test_a_killed_launcher_takes_its_children_and_its_key_with_it(ros_env, tmp_path, policy_dir):
    shm_before = _shm_files()
    run = Launch(ros_env, tmp_path / "run", "--scenario", "merge2", "--pool", "6", "--policy", str(policy_dir),
                 *PACED)  # paced: still running when the launcher is killed, on any machine
    try:
        pids = run.ready()
        key_dir = _key_file(pids["bridge"]).parent
        assert key_dir.is_dir() and key_dir.stat().st_mode & 0o777 == 0o700
        children = [pids["bridge"], *pids["agents"].values()]
        run.proc.kill()
        took = _gone_within(([key_dir], children), 10)
        reaper_done = _gone_within(([], [pids["reaper"]]), 30)  # it then cleans the shared memory
    finally:
        run.close()
    assert took is not None and took < 2, (took, [p for p in children if _alive(p)], key_dir.exists())
    assert reaper_done is not None
    _no_leftovers(pids, shm_before)


def test_a_stalled_controller_costs_only_its_deadlines(ros_env, tmp_path, policy_dir):
    # paced: 400 steps last 10 s at least, so the stall falls inside the episode on any machine
    run = Launch(ros_env, tmp_path / "run", "--scenario", "merge2", "--horizon", "400", "--pool", "4",
                 "--deadline", "0.2", "--policy", str(policy_dir), *PACED)
    try:
        pids = run.ready()
        time.sleep(0.5)
        agent = pids["agents"]["1"]
        os.kill(agent, signal.SIGSTOP)
        stopped = time.monotonic()
        time.sleep(2.0)
        os.kill(agent, signal.SIGCONT)
        stalled_s = time.monotonic() - stopped
        code, err = run.wait(timeout=240)
    finally:
        run.close()
    assert code == 0, err[-3000:]
    res = json.loads((tmp_path / "run" / "results.json").read_text())
    assert res["controller_restarts"] == []  # stalled, not dead
    # one missed 0.2 s deadline per step of the stall, a few more while it catches up on a busy
    # machine; then its late answers are refused as stale
    assert 1 <= res["commands_missing"] <= stalled_s / 0.2 + 8, (res["commands_missing"], stalled_s)
    assert res["commands_rejected"]["stale"] >= 1
    (ep,) = res["episodes"]
    assert ep["commands_applied"] > 100


def test_a_dead_bridge_stops_the_run_with_the_cause(ros_env, tmp_path, policy_dir):
    shm_before = _shm_files()
    run = Launch(ros_env, tmp_path / "run", "--scenario", "merge2", "--pool", "4", "--policy", str(policy_dir),
                 *PACED)  # still running when the bridge is killed
    try:
        pids = run.ready()
        os.kill(pids["bridge"], signal.SIGKILL)
        t0 = time.monotonic()
        code, err = run.wait(timeout=60)
        took = time.monotonic() - t0
    finally:
        run.close()
    assert code == 1 and "the bridge failed with exit code -9" in err, err[-2000:]
    assert took < 10
    _no_leftovers(pids, shm_before)


def test_a_bridge_without_controllers_fails_unless_partial_is_allowed(spawn, tmp_path, fleet_key):
    common = ["avfleet.cli", "bridge", "--scenario", "merge2", "--horizon", "10", "--pool", "4",
              "--ready-timeout", "2", "--key-file", fleet_key.path]
    alone = spawn(*common, "--out", str(tmp_path / "alone"), name="alone")
    assert alone.wait(timeout=120) == 2
    log = alone.log_path.read_text()
    assert "bridge: error: fleet not ready after 2 s: no controller for slots 0-3 in namespace /" in log
    assert "Traceback" not in log and not (tmp_path / "alone" / "bridge.json").exists()
    partial = spawn(*common, "--out", str(tmp_path / "partial"), "--allow-partial", name="partial")
    assert partial.wait(timeout=120) == 0, partial.log_path.read_text()[-2000:]
    (ep,) = json.loads((tmp_path / "partial" / "bridge.json").read_text())["episodes"]
    assert ep["commands_applied"] == 0 and ep["commands_missing"] > 0  # IDM drove every AV


def test_a_controller_says_what_it_waits_for_and_exits_when_the_bridge_is_gone(spawn, tmp_path, fleet_key,
                                                                                policy_dir):
    agent = spawn("avfleet.cli", "agent", "--slot", "0", "--pool", "1", "--policy", str(policy_dir),
                  "--key-file", fleet_key.path, "--bridge-gone-timeout", "2", name="agent")
    _wait_for(agent.log_path, "waiting for the bridge: no sumo_bridge node in namespace / yet", 60, agent)
    bridge = spawn("avfleet.cli", "bridge", "--scenario", "merge2", "--horizon", "20", "--pool", "1",
                   "--key-file", fleet_key.path, "--out", str(tmp_path / "bridge"), name="bridge")
    assert bridge.wait(timeout=120) == 0, bridge.log_path.read_text()[-2000:]
    t0 = time.monotonic()
    assert agent.wait(timeout=30) == 3
    assert time.monotonic() - t0 < 10
    assert "the bridge has been gone for over 2 s; exiting" in agent.log_path.read_text()


def test_a_pool_beyond_the_machine_is_refused_up_front(ros_env, tmp_path):
    r = subprocess.run([str(AVFLEET), "run", "--pool", "500", "--out", str(tmp_path / "run")], env=ros_env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert ("--pool 500 with 1 node(s) per process needs 500 controller processes; a domain has room for 110: "
            "give --nodes-per-process 5 or more") in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "run").exists()
    r = subprocess.run([str(AVFLEET), "run", "--pool", "501", "--nodes-per-process", "5"], env=ros_env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--pool: must be in [1, 500], got 501" in r.stderr


@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGTERM])
def test_a_hand_started_controller_stops_cleanly_on_hangup_and_terminate(spawn, fleet_key, policy_dir, sig):
    agent = spawn("avfleet.cli", "agent", "--slot", "0-1", "--pool", "2", "--policy", str(policy_dir),
                  "--key-file", fleet_key.path, name="agent")
    _wait_for(agent.log_path, "waiting for the bridge", 60, agent)
    agent.send_signal(sig)
    assert agent.wait(timeout=10) == 0
    assert "Traceback" not in agent.log_path.read_text() and "[FATAL]" not in agent.log_path.read_text()
