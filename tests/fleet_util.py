"""Helpers for the fleet tests: a policy whose actions vary, and running the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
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
