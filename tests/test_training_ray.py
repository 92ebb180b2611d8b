"""`avfleet train --ray-address`: the rollout workers as Ray actors on a cluster (a Ray head started
on 127.0.0.1 by the test), the learner here; the same seeds give the same iterations as local workers."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fleet_util import AVFLEET
from test_study_runs import ray_head  # noqa: F401  (the fixture)

from training import ray_rollout

pytestmark = pytest.mark.slow

# A budget of two iterations of short merge2 episodes, two workers.
TRAIN = ["--scenario", "merge2", "--horizon", "40", "--episodes-per-iter", "4", "--timesteps", "320", "--seed", "3",
         "--workers", "2", "--no-compile", "--no-progress"]
TIMING = {"steps_per_s", "collect_steps_per_s"}  # and every *_s column


def _rows(out: Path) -> list[dict]:
    with open(out / "progress.csv", newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIMING and not k.endswith("_s")} for r in csv.DictReader(f)]


def _ray_actor_pids() -> set[int]:
    found = set()
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and b"ray::RolloutWorker" in (entry / "cmdline").read_bytes():
                found.add(int(entry.name))
        except OSError:
            continue
    return found


def test_ray_workers_give_the_same_policy_as_local_workers(tmp_path, ray_head):  # noqa: F811
    local = subprocess.run([str(AVFLEET), "train", *TRAIN, "--out", str(tmp_path / "local")],
                           capture_output=True, text=True, timeout=600)
    assert local.returncode == 0, local.stderr[-3000:]
    proc = subprocess.Popen([str(AVFLEET), "train", *TRAIN, "--out", str(tmp_path / "ray"),
                             "--ray-address", ray_head["address"]], env=ray_head["env"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    actors = set()
    while proc.poll() is None:
        actors |= _ray_actor_pids()
        time.sleep(0.2)
    out, err = proc.communicate()
    assert proc.returncode == 0, err[-3000:]
    assert len(actors) == 2, "the rollout workers did not run as Ray actors"
    policy_line = [line for line in local.stdout.splitlines() if line.startswith("policy ")]
    assert policy_line and policy_line[0].split()[1] == [
        line for line in out.splitlines() if line.startswith("policy ")][0].split()[1]
    assert _rows(tmp_path / "ray") == _rows(tmp_path / "local") and len(_rows(tmp_path / "local")) == 2


def test_a_bad_ray_address_is_refused_with_the_cause(tmp_path):
    r = subprocess.run([str(AVFLEET), "train", *TRAIN, "--out", str(tmp_path / "x"), "--ray-address",
                        "127.0.0.1:1"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "--ray-address 127.0.0.1:1" in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = subprocess.run([str(AVFLEET), "train", *TRAIN, "--workers", "0", "--out", str(tmp_path / "y"),
                        "--ray-address", "127.0.0.1:1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "must be >= 1 with --ray-address" in r.stderr, r.stderr


LOCAL_ONLY_CHECK = """
import os, sys
from training import ray_rollout
if sys.argv[1] == "imported":
    import ray  # noqa: F401  (before connect: too late to declare the cluster local-only)
try:
    ray_rollout.connect("127.0.0.1:1")
except ray_rollout.RayError as e:
    print(e)
from ray._private import ray_constants
print(os.environ.get(ray_rollout.LOCAL_ONLY), ray_constants.ENABLE_RAY_CLUSTER)
"""


def test_a_loopback_head_is_joined_as_a_local_only_cluster():
    # Unset, Ray swaps 127.0.0.1 for the host's outside address and connects there; connect()
    # declares the cluster local-only before Ray is imported (nothing listens at port 1, so nothing
    # connects here), and refuses to go on when Ray was imported first.
    env = {k: v for k, v in os.environ.items() if k != ray_rollout.LOCAL_ONLY}
    fresh = subprocess.run([sys.executable, "-c", LOCAL_ONLY_CHECK, "fresh"], env=env, capture_output=True,
                           text=True, timeout=120)
    assert fresh.stdout.splitlines()[-1] == "0 False", fresh.stdout + fresh.stderr
    assert "no Ray head answers there" in fresh.stdout
    late = subprocess.run([sys.executable, "-c", LOCAL_ONLY_CHECK, "imported"], env=env, capture_output=True,
                          text=True, timeout=120)
    assert "Ray was imported before RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 was set" in late.stdout, late.stdout + late.stderr
    assert ray_rollout.is_loopback("127.0.0.1:6390") and ray_rollout.is_loopback("[::1]:6390")
    assert not ray_rollout.is_loopback("10.0.0.2:6390")
