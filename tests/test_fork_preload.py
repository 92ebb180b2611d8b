"""The fork server's preload covers all a controller process imports before its node runs.

What it leaves out, each of a fleet's forked controllers imports again at launch, on two shared
cores (avfleet/fork_preload.py says what that cost). A real controller, real rclpy.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "merge2_attention"


def test_a_controller_imports_nothing_beyond_the_preload(spawn, ros_env, tmp_path, fleet_key):
    report = tmp_path / "imported.json"
    path = [str(Path(__file__).parent)] + [p for p in [ros_env.get("PYTHONPATH")] if p]
    env = ros_env | {"PYTHONPATH": os.pathsep.join(path)}
    proc = spawn("preload_probe", str(report), "agent", "--slot", "1", "--pool", "3", "--policy", str(CHECKPOINT),
                 "--key-file", fleet_key.path, env=env)
    deadline = time.monotonic() + 60
    while not report.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert report.exists(), f"the controller never reached its spin loop; log:\n{proc.log_path.read_text()}"
    imported = json.loads(report.read_text())
    assert imported == [], f"add these to avfleet/fork_preload.py: {imported}"
