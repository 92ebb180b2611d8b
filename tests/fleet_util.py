"""Helpers for the fleet tests: a policy whose actions vary, and running the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

AVFLEET = Path(sys.executable).with_name("avfleet")


def make_policy(path: Path, seed: int = 3, max_rel_pos: int = 3) -> Path:
    """A random attention policy with a strong head, so its actions differ from IDM and each other."""
    import torch

    from fleet_policy import Policy, PolicyConfig, save_checkpoint
    from merge_scenario import FEATURE_NAMES

    policy = Policy.create(PolicyConfig(max_rel_pos=max_rel_pos), list(FEATURE_NAMES), seed=seed)
    with torch.no_grad():
        policy.net.pi_head.weight.mul_(100.0)
    save_checkpoint(path, policy, overwrite=True)
    return path


def avfleet(env: dict, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([str(AVFLEET), *args], env=env, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def run_fleet(env: dict, out: Path, *args: str, timeout: float = 240) -> dict:
    r = avfleet(env, "run", "--out", str(out), *args, timeout=timeout)
    assert r.returncode == 0, f"avfleet run failed ({r.returncode}):\n{r.stdout}\n{r.stderr[-3000:]}"
    return json.loads((out / "results.json").read_text())


def inprocess_episode(policy_dir, scenario, horizon, seed, pool, loss=0.0):
    """`avfleet eval` of the same episode: the same decisions, in one process, without ROS."""
    # The fleet's environment, not an empty one: OpenBLAS picks its kernels by OPENBLAS_CORETYPE, and
    # another kernel changes the policy's actions in their last bits.
    with tempfile.TemporaryDirectory() as d:
        r = avfleet(dict(os.environ), "eval", "--scenario", scenario, "--policy", str(policy_dir), "--horizon", str(horizon),
                    "--seed", str(seed), "--pool", str(pool), "--loss", str(loss), "--episodes", "1",
                    "--no-progress", "--json", f"{d}/eval.json")
        assert r.returncode == 0, r.stderr
        res = json.loads(open(f"{d}/eval.json").read())
    assert res["evaluation"] == "decentralised"
    (ep,) = res["episodes"]
    return ep
