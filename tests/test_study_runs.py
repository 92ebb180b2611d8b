"""`avfleet study` for real: a spec's runs trained, interrupted and resumed, evaluated and tabled, locally
and through a Ray head bound to loopback; the loss sweep after each training; every committed study's
figures and tables regenerated from its logs alone, bit for bit.

The spec, plan and render by hand (hand-written logs, variants, bad specs) are in test_study_spec.py."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from conftest import session_members
from study_util import SWEEP, TINY, rows, study_cmd, write_spec

import experiments.executors
import experiments.folder
import experiments.plan
import experiments.render
import experiments.spec
from fleet_contract import rosenv
from training import ppo

ROOT = Path(__file__).resolve().parents[1]
RAY = str(Path(sys.executable).with_name("ray"))


def tiny_cfg(out: Path, seed: int, steps: int) -> ppo.PPOConfig:
    """The spec's training settings, as `avfleet train` builds them from its options."""
    return ppo.PPOConfig(scenario="merge0", arch="attention", timesteps=steps, seed=seed, out=str(out), workers=0,
                         compile=False, reward="flow", episodes_per_iter=2, max_rel_pos=1, progress=False,
                         env_overrides={"horizon": 50})


# -- locally: interrupted, resumed, evaluated -------------------------------------------------------

def test_local_study_resumes_an_interrupted_run_and_evaluates(tmp_path):
    steps = 600  # 6 iterations
    spec = write_spec(tmp_path, steps)
    runs = tmp_path / "runs"
    reference = ppo.train(tiny_cfg(tmp_path / "ref", 0, steps))["policy_hash"]  # never interrupted
    ppo.train(tiny_cfg(runs / "k1_s0", 0, 300))  # a run interrupted after its third iteration
    proc = subprocess.Popen(study_cmd(spec, "--workers", "2"), cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not (runs / "k1_s1" / "train.log").exists():
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < deadline, "the second training did not start within 120 s"
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)  # the study stops its trainings as a Ctrl-C would
        out, _ = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130 and "interrupted" in out, out
    assert not session_members({proc.pid}), "a training outlived the interrupted study"
    assert experiments.folder.reached(runs / "k1_s1" / "progress.csv") < steps  # stopped, not left to finish
    assert not (tmp_path / "tiny" / "logs" / "k1_s1").exists()  # unfinished runs stay out of the study folder

    res = subprocess.run(study_cmd(spec, "--workers", "2", "--json", str(tmp_path / "summary.json")), cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    by_run = {r["run"]: r for r in summary["runs"]}
    assert by_run["k1_s0"]["state"] in ("resumed", "done") and by_run["k1_s0"]["steps"] == steps
    assert by_run["k1_s1"]["state"] in ("trained", "resumed") and by_run["k1_s1"]["steps"] == steps
    # (IDM's baseline may have finished before the interrupt: then it is not run again)
    assert set(summary["evaluated"]) - {"IDM on merge0"} == {"k1_s0 on merge0", "k1_s1 on merge0"}
    assert not summary["failed"]
    # the resumed run is the uninterrupted one: no iteration lost or repeated, the same final policy
    assert "--resume" in (runs / "k1_s0" / "train.log").read_text()
    for run in ("k1_s0", "k1_s1"):
        assert [int(r["iteration"]) for r in rows(runs / run / "progress.csv")] == list(range(1, 7))
    assert by_run["k1_s0"]["policy_hash"] == reference
    folder = tmp_path / "tiny"
    for run in ("k1_s0", "k1_s1"):
        assert (folder / "logs" / run / "progress.csv").read_bytes() == (runs / run / "progress.csv").read_bytes()
        assert experiments.folder.policy_hash(folder / "logs" / run / "policy") == by_run[run]["policy_hash"]
        ev = json.loads((folder / "evals" / "merge0" / f"{run}.json").read_text())
        assert ev["policy_hash"] == by_run[run]["policy_hash"] and [e["seed"] for e in ev["episodes"]] == [1000, 1001]
        assert ev["config"]["horizon"] == 40 and ev["evaluation"] == "decentralised"
    idm = json.loads((folder / "evals" / "merge0" / "idm.json").read_text())
    assert idm["controller"] == "idm" and [e["seed"] for e in idm["episodes"]] == [1000, 1001]
    table = (folder / "tables" / "table.md").read_text()
    assert "| C = 3 | merge0 | 2 | " in table and "| IDM | merge0 | - | " in table
    assert (folder / "figures" / "curves.png").read_bytes().startswith(b"\x89PNG")
    # nothing left to do: a rerun would only regenerate the figures
    assert experiments.plan.plan(experiments.spec.load_spec(str(spec)), runs) == ([], [], 0)
    # a larger budget extends the same runs (and re-evaluates them)
    bigger = experiments.spec.load_spec(str(write_spec(tmp_path / "bigger", steps + 100)))
    queue, _, total = experiments.plan.plan(dataclasses.replace(bigger, folder=folder, runs_dir=runs), runs)
    assert sorted(t["name"] for t in queue if t["kind"] == "train") == ["k1_s0", "k1_s1"] and total == 4
    assert not any(t["inputs"] for t in queue if t["kind"] == "train")  # the run folders hold their state
    # ... and continues them from the study folder's logs where the run folders are gone (a fresh checkout)
    assert (folder / "logs" / "k1_s0" / "trainer_state.pt").read_bytes() == (runs / "k1_s0" / "trainer_state.pt").read_bytes()
    fresh = tmp_path / "fresh-runs"
    queue, _, _ = experiments.plan.plan(dataclasses.replace(bigger, folder=folder, runs_dir=fresh), fresh)
    task = next(t for t in queue if t["name"] == "k1_s0")
    assert sorted(task["inputs"]) == ["config.json", "progress.csv", "trainer_state.pt"]
    res = experiments.executors.execute(task)
    assert res["state"] == "resumed", res["tail"]
    assert [int(r["iteration"]) for r in rows(fresh / "k1_s0" / "progress.csv")] == list(range(1, 8))
    assert experiments.folder.reached(fresh / "k1_s0" / "progress.csv") == steps + 100
    # the same policy as one run of the larger budget, never stopped
    assert experiments.folder.policy_hash(fresh / "k1_s0" / "policy") == ppo.train(tiny_cfg(tmp_path / "ref7", 0, steps + 100))[
        "policy_hash"]


# -- the committed studies ----------------------------------------------------------------------------

@pytest.mark.parametrize("spec", sorted((ROOT / "studies").glob("*.toml")), ids=lambda p: p.name)
def test_committed_figures_and_tables_regenerate_bit_for_bit(spec, tmp_path):
    """Every committed figure and table of a study, from its committed logs alone."""
    study = experiments.spec.load_spec(str(spec))
    made = [p for p in sorted(study.folder.glob("figures/*.png")) + sorted(study.folder.glob("tables/*.md"))]
    if not made:
        pytest.skip(f"{study.folder} holds no figure or table yet")
    copy = tmp_path / spec.name
    shutil.copy(spec, copy)
    shutil.copytree(study.folder, tmp_path / study.folder.name, ignore=shutil.ignore_patterns("figures", "tables"))
    out = experiments.render.regenerate(experiments.spec.load_spec(str(copy)))
    assert not out["unchanged"]
    again = sorted((tmp_path / study.folder.name).glob("figures/*.png")) + \
        sorted((tmp_path / study.folder.name).glob("tables/*.md"))
    assert [p.name for p in again] == [p.name for p in made]
    for a, b in zip(made, again):
        assert a.read_bytes() == b.read_bytes(), f"{a} does not regenerate from its logs"


# -- the loss sweep (figure 1c) ---------------------------------------------------------------------

def test_a_loss_sweep_follows_each_training_and_makes_its_figure(tmp_path):
    spec = write_spec(tmp_path, 200, TINY + SWEEP)
    res = subprocess.run(study_cmd(spec, "--json", str(tmp_path / "summary.json")), cwd=tmp_path,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert {"k1_s0 loss sweep", "k1_s1 loss sweep", "IDM on merge0, the sweep's seeds"} <= set(summary["evaluated"])
    folder = tmp_path / "tiny"
    study = experiments.spec.load_spec(str(spec))
    sweeps = {}
    for r in summary["runs"]:
        sweeps[r["run"]] = json.loads((folder / "sweeps" / f"{r['run']}.json").read_text())
        assert sweeps[r["run"]]["policy_hash"] == r["policy_hash"] and study.sweep.made(sweeps[r["run"]])
        assert [x["rate"] for x in sweeps[r["run"]]["rates"]] == [0.0, 0.5]
    idm = json.loads((folder / "sweeps" / "idm.json").read_text())
    assert [e["seed"] for e in idm["episodes"]] == [100, 101] and idm["config"]["horizon"] == 40
    table = (folder / "tables" / "loss.md").read_text()
    # the line is the two seeds' mean at each rate
    want = (sweeps["k1_s0"]["rates"][1]["system_mean_speed"] + sweeps["k1_s1"]["rates"][1]["system_mean_speed"]) / 2
    assert "| C = 3 | 2 | 0.5 | " in table and f" | {want:.2f} ± " in table
    assert "| IDM | | any | " in table and "sweep-loss --scenario merge0 --rates 0.0,0.5 --seed 100" in table
    png = (folder / "figures" / "loss.png").read_bytes()
    assert png.startswith(b"\x89PNG")
    assert experiments.plan.plan(study, tmp_path / "runs") == ([], [], 0)  # every sweep is current: nothing to do
    # a sweep of other settings, or of another policy, is not counted and is run again
    other = experiments.spec.load_spec(str(write_spec(tmp_path / "other", 200, TINY + SWEEP.replace("rates = [0, 0.5]",
                                                                                    "rates = [0, 0.8]"))))
    other = dataclasses.replace(other, folder=folder)
    queue, _, total = experiments.plan.plan(other, tmp_path / "runs")
    assert sorted(t["name"] for t in queue) == ["k1_s0 loss sweep", "k1_s1 loss sweep"] and total == 2
    assert experiments.render.render_loss_figure(other, other.loss_figures[0]) is None
    (folder / "logs" / "k1_s1" / "policy" / "policy.json").write_text(json.dumps({"content_hash": "f" * 16}))
    experiments.render.regenerate(study)
    assert "| C = 3 | 1 | 0.5 | " in (folder / "tables" / "loss.md").read_text()


# -- through Ray ------------------------------------------------------------------------------------

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback(addr_hex: str) -> bool:
    """An address as /proc/net/{tcp,udp}{,6} write it: 127.0.0.0/8, ::1 or ::ffff:127.x."""
    v4 = addr_hex[-8:] if len(addr_hex) == 32 and addr_hex[:24] == "0000000000000000FFFF0000" else addr_hex
    if len(v4) == 8:
        return v4[6:8] == "7F"
    return addr_hex == "00000000000000000000000001000000"


def sockets(pid: int) -> list[tuple[str, str, str, str]]:
    """(table, local, remote, state) of every TCP and UDP socket process ``pid`` holds."""
    try:
        return rosenv.sockets(pid)
    except OSError:  # the process ended meanwhile
        return []


def descendants(pids: set[int]) -> set[int]:
    """``pids`` and every live process below them."""
    parent = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            parent[int(entry.name)] = int(stat[stat.rindex(")") + 2:].split()[1])
    found, grew = set(pids), True
    while grew:
        more = {p for p, pp in parent.items() if pp in found} - found
        found |= more
        grew = bool(more)
    return found


def mentions(text: str) -> list[int]:
    """PIDs of live processes whose command line holds ``text`` (the Ray head's own temp folder)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and entry.name != str(os.getpid()):
            try:
                if text in (entry / "cmdline").read_text():
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


@pytest.fixture
def ray_head():
    """A Ray head on 127.0.0.1 only (no dashboard, no usage reporting), in a session of its own; at
    teardown it is stopped by the PIDs it started and the test fails if any is left."""
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's unix sockets live under it
    port = free_port()
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0",
               # `ray start` swaps a node IP of 127.0.0.1 for the host's address unless the cluster is
               # declared local-only (Ray's switch for Windows and macOS, where that is the default)
               RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0",
               RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S="0")  # SIGTERM stops the node now, not after 30 s
    log = open(Path(temp) / "head.log", "w")
    head = subprocess.Popen([RAY, "start", "--head", "--block", "--node-ip-address", "127.0.0.1", "--port", str(port),
                             "--ray-client-server-port", str(free_port()), "--include-dashboard", "false",
                             "--disable-usage-stats", "--num-cpus", "2", "--object-store-memory", str(100 * 2 ** 20),
                             "--temp-dir", temp], env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while "Ray runtime started" not in (Path(temp) / "head.log").read_text():
            assert head.poll() is None, (Path(temp) / "head.log").read_text()[-3000:]
            assert time.monotonic() < deadline, "the Ray head did not start within 120 s"
            time.sleep(0.2)
        yield {"address": f"127.0.0.1:{port}", "pid": head.pid, "env": env, "temp": temp}
    finally:
        head.send_signal(signal.SIGTERM)  # `ray start --block` stops the processes it started
        deadline = time.monotonic() + 30
        while (session_members({head.pid}) or mentions(temp)) and time.monotonic() < deadline:
            time.sleep(0.2)
        left = sorted(set(session_members({head.pid}) + mentions(temp)))
        for pid in left:
            os.kill(pid, signal.SIGKILL)
        head.wait(timeout=10)
        log.close()
        shutil.rmtree(temp, ignore_errors=True)
        assert not left, f"Ray processes left after SIGTERM: {left}"


def test_study_through_a_ray_head_on_loopback(tmp_path, ray_head):
    spec = write_spec(tmp_path, 200)
    runs = tmp_path / "ray-runs"
    proc = subprocess.Popen(study_cmd(spec, "--ray-address", ray_head["address"], "--runs-dir", str(runs),
                                      "--json", str(tmp_path / "summary.json")),
                            cwd=tmp_path, env=ray_head["env"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    seen, outside, in_ray = set(), [], set()
    try:
        deadline = time.monotonic() + 300
        while proc.poll() is None:
            assert time.monotonic() < deadline, "the study did not finish within 300 s"
            ray_side = set(session_members({ray_head["pid"]}))
            for pid in descendants(ray_side | {proc.pid}):
                for table, local, remote, state in sockets(pid):
                    seen.add((table, local, state))
                    listening = table.startswith("udp") or state == "0A"
                    if not loopback(local.split(":")[0]) or not (listening or loopback(remote.split(":")[0])):
                        outside.append((pid, table, local, remote, state))
                if pid in ray_side:
                    try:
                        if " train " in (Path(f"/proc/{pid}/cmdline").read_text().replace("\0", " ")):
                            in_ray.add(pid)
                    except OSError:
                        pass
            time.sleep(0.3)
        out = proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out
    assert not outside, f"sockets off loopback: {outside}"
    assert any(state == "0A" for _, _, state in seen), "no listening socket seen: the check saw nothing"
    assert in_ray, "no training ran inside the Ray head's processes"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [(r["run"], r["state"], r["steps"]) for r in summary["runs"]] == [("k1_s0", "trained", 200),
                                                                             ("k1_s1", "trained", 200)]
    for run in ("k1_s0", "k1_s1"):
        d = runs / run
        assert (d / "trainer_state.pt").exists() and (d / "policy" / "policy.json").exists()
        assert [int(r["iteration"]) for r in rows(d / "progress.csv")] == [1, 2]
        assert (tmp_path / "tiny" / "logs" / run / "progress.csv").read_bytes() == (d / "progress.csv").read_bytes()
    table = (tmp_path / "tiny" / "tables" / "table.md").read_text()
    assert "| C = 3 | merge0 | 2 | " in table and "| IDM | merge0 | - | " in table
    # the table is the logs': regenerated without Ray or run folders, it is the same
    shutil.rmtree(runs)
    experiments.render.regenerate(experiments.spec.load_spec(str(spec)))
    assert (tmp_path / "tiny" / "tables" / "table.md").read_text() == table
