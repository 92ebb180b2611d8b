"""Training throughput for `avfleet bench`: PPO iterations of a copy of a training run (its weights,
optimiser state and settings, resumed in a temporary folder; the run itself is not touched). An
untrained policy keeps about twice the AVs of a trained one on merge2's road, and the update's cost
grows with them, so the figure that matters is a trained run's."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any, NamedTuple


class Run(NamedTuple):
    """A training run folder, read once: its settings, policy architecture and trainer state."""
    path: Path
    config: Any    # training.ppo.PPOConfig
    policy: Any    # fleet_policy.PolicyConfig
    state: dict


def read_run(path: Path) -> Run:
    import dataclasses
    import json

    import torch

    from fleet_policy import PolicyConfig
    from training.config import SAVED_BEFORE
    from training.ppo import STATE_FILE, PPOConfig

    saved = json.loads((path / "config.json").read_text())
    names = {f.name for f in dataclasses.fields(PPOConfig)}
    config = PPOConfig(**{**SAVED_BEFORE, **{k: v for k, v in saved.items() if k in names}})
    return Run(path, config, PolicyConfig.from_dict(saved["policy"]), torch.load(path / STATE_FILE, weights_only=True))


def default_update(run: Run) -> dict[str, Any]:
    """The PPO update settings of today's defaults where ``run`` was trained with others ({} if none)."""
    import dataclasses

    from training.ppo import PPOConfig

    defaults = {f.name: f.default for f in dataclasses.fields(PPOConfig) if f.name in UPDATE_SETTINGS}
    return {k: v for k, v in defaults.items() if getattr(run.config, k) != v}


# What decides the PPO update's work per iteration (docs/training.md, "Throughput").
UPDATE_SETTINGS = ("update_epochs", "minibatch_steps", "minibatch_order")


def train_copy(run: Run, iterations: int, threads: int = 1, update: dict[str, Any] | None = None) -> dict:
    """``iterations`` more PPO iterations of a copy of ``run``; the first (compiling any new width) is
    reported apart, the rest averaged. ``update``: other PPO update settings for the copy (its state
    says it was trained with them, so that it resumes), to time them on the run's own weights."""
    import csv
    import dataclasses
    import shutil

    import torch

    from training.envs import EnvSpec
    from training.ppo import PROGRESS_CSV, STATE_FILE, train

    horizon = EnvSpec(run.config.scenario, run.config.env_overrides).horizon()
    with tempfile.TemporaryDirectory(prefix="avfleet-bench-train-") as d:
        for name in ("config.json", STATE_FILE, PROGRESS_CSV):
            shutil.copy2(run.path / name, Path(d) / name)
        update = update or {}
        if update:
            state = dict(run.state, config={**run.config.to_dict(), **run.state["config"], **update})
            torch.save(state, Path(d) / STATE_FILE)
        reached = run.state["global_step"]
        # The copy resumes from the run's own state: a warm start's weights (init_from, which may
        # have moved since) would be overwritten by it.
        cfg = dataclasses.replace(run.config, **update, out=d, resume=True, progress=False, threads=threads,
                                  checkpoint_every=10**6, init_from=None,
                                  timesteps=reached + iterations * run.config.episodes_per_iter * horizon)
        t = time.perf_counter()
        train(cfg)
        total = time.perf_counter() - t
        with open(Path(d) / PROGRESS_CSV, newline="") as f:
            rows = [r for r in csv.DictReader(f) if int(r["timesteps"]) > reached]
    it = [{k: float(r[k]) for k in ("collect_s", "update_s")}
          | {"steps": int(r["timesteps"]) - (int(rows[i - 1]["timesteps"]) if i else reached)}
          for i, r in enumerate(rows)]
    steady = it[1:] or it
    steps = sum(r["steps"] for r in steady)
    wall = sum(r["collect_s"] + r["update_s"] for r in steady)
    collect = sum(r["collect_s"] for r in steady)
    return {"iterations": len(it), "first_iteration": it[0], "steady_iterations": len(steady),
            "update": {k: getattr(cfg, k) for k in UPDATE_SETTINGS},
            "steps_per_s": steps / wall, "collect_steps_per_s": steps / collect,
            "collect_s_per_iter": collect / len(steady),
            "update_s_per_iter": sum(r["update_s"] for r in steady) / len(steady), "total_wall_s": total}
