"""What test_study_spec.py and test_study_runs.py share: the tiny study's spec (and its loss sweep), written
to a folder, the `avfleet study` command line, and a CSV reader."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

AVFLEET = str(Path(sys.executable).with_name("avfleet"))

# Two tiny runs of one group on merge0 (iterations of 2 episodes of 50 steps), evaluated on merge0.
TINY = """
[study]
title = "tiny"
runs_dir = "{runs}"

[train]
scenario = "merge0"
arch = "attention"
timesteps = {steps}
horizon = 50
episodes_per_iter = 2
workers = 0
compile = false
reward = "flow"
seeds = [0, 1]

[[runs]]
name = "k{{max_rel_pos}}"
label = "C = {{C}}"
max_rel_pos = 1

[eval]
scenarios = ["merge0"]
seed = 1000
episodes = 2
horizon = 40

[[figure]]
name = "curves"
title = "tiny"

[[table]]
name = "table"
title = "tiny"
"""


def write_spec(folder: Path, steps: int, text: str = TINY) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    spec = folder / "tiny.toml"
    spec.write_text(text.format(runs=folder / "runs", steps=steps))
    return spec


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def study_cmd(spec: Path, *args: str) -> list[str]:
    return [AVFLEET, "study", str(spec), "--no-progress", *args]


# The loss sweep (figure 1c), appended to TINY.
SWEEP = """
[sweep]
scenario = "merge0"
rates = [0, 0.5]
seed = 100
episodes = 2
horizon = 40
via = "inprocess"

[[loss_figure]]
name = "loss"
title = "tiny loss"
"""
