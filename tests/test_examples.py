"""The scripts in examples/ run as a user runs them, against real fleets."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros
REPO = Path(__file__).resolve().parents[1]


def _run(ros_env, *argv: str) -> str:
    r = subprocess.run([sys.executable, *argv], cwd=REPO, env=ros_env, capture_output=True, text=True, timeout=400,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    return r.stdout


def test_the_loss_loop_runs_one_fleet_per_rate(ros_env, tmp_path):
    out = _run(ros_env, "examples/loss_loop.py", "--rates", "0,0.5", "--horizon", "60", "--out", str(tmp_path))
    lines = [line for line in out.splitlines() if line.startswith("loss ")]
    assert [line.split(":")[0] for line in lines] == ["loss 0.0", "loss 0.5"]
    assert "delivered 1.00" in lines[0] and "delivered 0.5" in lines[1]
    assert (tmp_path / "loss_0.5" / "results.json").exists()


def test_the_swap_example_changes_policy_at_its_step(ros_env, tmp_path):
    # The example paces its fleet at 10x real time: step 300 is at least 30 s after the first, time
    # enough for a swap that takes a few seconds, on any machine.
    out = _run(ros_env, "examples/swap_mid_run.py", "--at-step", "300", "--horizon", "320", "--out", str(tmp_path))
    assert "swap accepted" in out
    spans = [line for line in out.splitlines() if line.startswith("policy ")]
    assert len(spans) == 2 and spans[0].endswith("-299") and "drove steps 300-" in spans[1]


def test_the_api_refuses_bad_options_with_a_clear_error():
    from fleet_launch import Fleet
    from fleet_launch.commandline import CommandError

    with pytest.raises(CommandError, match="unknown option 'pools'"):
        Fleet(pools=3)
    with pytest.raises(CommandError, match="--pool"):
        Fleet(pool=0)
