"""scripts/context_probe.py: the documented stall of a merge0-trained attention seed on merge2, and bad inputs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
STALLING = REPO / "checkpoints" / "flow" / "merge0_2400k" / "merge0_attention_s2" / "policy"


def probe(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "scripts" / "context_probe.py"), *args],
                          capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)


def test_the_stalled_leader_would_pull_away_with_a_merge0_sized_context(tmp_path):
    # CHANGELOG.md, "Why two merge0 attention seeds stall merge2"
    r = probe("--policy", str(STALLING), "--scenario", "merge2", "--seed", "1000", "--step", "300",
              "--json", str(tmp_path / "p.json"))
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "p.json").read_text())
    assert res["avs"] == 16 and res["trained_on"] == "merge0"
    assert res["lead_features"]["speed"] == 0.0 and res["lead_features"]["lead_gap"] == 1.0
    accel = res["accel_by_avs_behind"]
    assert len(accel) == res["avs"]
    assert accel[:4] == [1.5] * 4  # up to merge0's 3-4 AVs: full throttle
    assert accel[-1] == pytest.approx(-0.267, abs=1e-3)  # merge2's 16: it brakes at speed 0
    assert "<- all of them" in r.stdout


@pytest.mark.parametrize("args, message", [
    (["--policy", str(REPO / "checkpoints" / "flow" / "merge0_mlp_s0")], "only attention decides from a context"),
    (["--policy", str(STALLING), "--step", "750"], "--step must be in [0, 750)"),
    (["--policy", str(REPO / "checkpoints")], "context_probe: "),
])
def test_bad_inputs_are_refused_in_one_line(args, message):
    r = probe(*args)
    assert r.returncode != 0
    assert message in r.stderr and "Traceback" not in r.stderr
