#!/usr/bin/env python
"""Where a training iteration's CPU goes, for a PPO update setting: py-spy over a copy of a training run.

Developer tool: it backs docs/BENCHMARKS.md, "Where the time goes" (`avfleet bench --sections train`
gives the product's training speed, this script the shares of its parts).

    .venv/bin/python scripts/profile_training.py [--run checkpoints/demand/merge2_attention_s0] \
        [--update-epochs 10 --minibatch-order random] [--iterations 3]

It runs ``benchmarks.training_copy.train_copy`` (iterations of a copy of the run, resumed under
the given update settings) under `py-spy record --subprocesses` (running threads only, 50 Hz), and
sorts every sample of the trainer and its rollout workers into what it was doing, by the first of
these its stack holds: compiling, the policy's half of the update, the value's half (rollout
worker 0), the old policy's values, a rollout's libsumo calls (its step and the reads of the
observation), its policy forward, the rest of a rollout, and anything else (start-up, imports,
logging). Shares are of all samples, every process.
"""

from __future__ import annotations

import argparse
import collections
import subprocess
import sys
import tempfile
from pathlib import Path

# (category, marks): a sample goes to the first category a frame of whose stack holds one of its marks
CATEGORIES = (
    ("compiling", ("compile_fx", "codecache", "async_compile", "_compile_inner", "compile_file")),
    ("update: policy half", ("ppo_epochs",)),
    ("update: value half (worker 0)", ("run_value_update",)),
    ("old policy's values", ("old_policy_quantities",)),
    ("rollout: libsumo (step and reads)", ("libsumo",)),
    ("rollout: policy forward", ("numpy_forward", "NumpyForward")),
    ("rollout: the rest", ("run_episode",)),
)

CHILD = """
import sys
from pathlib import Path
from benchmarks import training_copy
run = training_copy.read_run(Path(sys.argv[1]))
r = training_copy.train_copy(run, int(sys.argv[4]), update={"update_epochs": int(sys.argv[2]),
                                                             "minibatch_order": sys.argv[3]})
print(f"steps/s {r['steps_per_s']:.0f}, collection {r['collect_s_per_iter']:.2f} s, update {r['update_s_per_iter']:.2f} s "
      f"per iteration ({r['update']})")
"""


def category(stack: str) -> str:
    frames = stack.split(";")
    for name, marks in CATEGORIES:
        if any(m in f for f in frames for m in marks):
            return name
    return "other"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", default="checkpoints/demand/merge2_attention_s0")
    p.add_argument("--update-epochs", type=int, default=10)
    p.add_argument("--minibatch-order", default="random", choices=("random", "by-width"))
    p.add_argument("--iterations", type=int, default=3)
    args = p.parse_args()
    spy = Path(sys.executable).with_name("py-spy")
    with tempfile.TemporaryDirectory() as d:
        raw = Path(d) / "profile.raw"
        subprocess.run([str(spy), "record", "--subprocesses", "--format", "raw", "-r", "50", "-o", str(raw), "--",
                        sys.executable, "-c", CHILD, args.run, str(args.update_epochs), args.minibatch_order,
                        str(args.iterations)], check=True)
        counts: collections.Counter[str] = collections.Counter()
        for line in raw.read_text().splitlines():
            stack, _, n = line.rpartition(" ")
            if n.isdigit():
                counts[category(stack)] += int(n)
    total = sum(counts.values())
    print(f"{total} samples (50 Hz, running threads of the trainer and its workers)")
    for name in [c for c, _ in CATEGORIES] + ["other"]:
        print(f"  {name:32s} {100 * counts[name] / max(total, 1):5.1f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
