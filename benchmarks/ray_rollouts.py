"""Rollouts across a Ray cluster for `avfleet bench --sections ray --ray-address HOST:PORT`.

The rollout half of training (``training.ray_rollout``) with 1, 2 and 4 Ray actors on the cluster,
each the periodic default's training run's policy on its scenario: environment steps per second,
and from the one-actor figure the cost of one worker, which gives the rollout rate to expect on a
cluster of N nodes of C cores (N x C workers, each at that cost) and the training rate once the
PPO update (which stays on the learner) is added.
"""

from __future__ import annotations

import time

WORKERS = (1, 2, 4)


def rollout_rate(address: str, run, workers: int, episodes: int) -> dict:
    """``episodes`` episodes of ``run``'s scenario on ``workers`` actors, after one warm-up each."""
    from fleet_policy import ObservationSpec
    from training.envs import EnvSpec
    from training.ppo import TRAIN_SEED_BASE
    from training.ray_rollout import RayRolloutPool
    from training.rollout import Job

    spec = EnvSpec(run.config.scenario, dict(run.config.env_overrides))
    obs = ObservationSpec(spec.feature_names())
    with RayRolloutPool(address, spec, run.policy.to_dict(), obs.to_dict(), spec.accel_bounds(), workers) as pool:
        pool.set_weights(run.state["net"])
        pool.run([Job(-1 - k, TRAIN_SEED_BASE + k, k) for k in range(workers)])  # start each simulation
        jobs = [Job(e, TRAIN_SEED_BASE + 100 + e, 100 + e) for e in range(episodes)]
        t = time.perf_counter()
        trajs = pool.run(jobs)
        wall = time.perf_counter() - t
    steps = sum(tr.steps for tr in trajs)
    return {"workers": workers, "episodes": episodes, "steps": steps, "wall_s": wall, "steps_per_s": steps / wall}


def expected(per_worker_steps_per_s: float, nodes: int, cores: int, steps_per_iter: int, update_s: float | None):
    """Rollout and training rates on ``nodes`` x ``cores`` workers at the measured per-worker rate."""
    rollout = per_worker_steps_per_s * nodes * cores
    train = None if update_s is None else steps_per_iter / (steps_per_iter / rollout + update_s)
    return {"nodes": nodes, "cores": cores, "rollout_steps_per_s": rollout, "train_steps_per_s": train}


def section_ray(address: str, run, episodes: int, update_s: float | None) -> dict:
    from training.envs import EnvSpec

    rates = [rollout_rate(address, run, w, max(episodes, w)) for w in WORKERS]
    per_worker = rates[0]["steps_per_s"]
    horizon = EnvSpec(run.config.scenario, run.config.env_overrides).horizon()
    steps_per_iter = run.config.episodes_per_iter * horizon
    return {"address": address, "rates": rates, "per_worker_steps_per_s": per_worker,
            "steps_per_iter": steps_per_iter, "update_s": update_s,
            "expected": [expected(per_worker, n, c, steps_per_iter, update_s) for n, c in ((1, 2), (4, 2), (8, 16))]}


def markdown(r: dict) -> list[str]:
    lines = [f"## Rollouts on a Ray cluster ({r['address']})", "",
             "Ray actors running the periodic default's training policy on its scenario, after one warm-up "
             "episode each.", "",
             "| actors | episodes | env steps/s | per actor | vs 1 actor |", "|---|---|---|---|---|"]
    one = r["rates"][0]["steps_per_s"]
    for x in r["rates"]:
        lines.append(f"| {x['workers']} | {x['episodes']} | {x['steps_per_s']:.0f} | "
                     f"{x['steps_per_s'] / x['workers']:.0f} | {x['steps_per_s'] / one:.2f}x |")
    update = (f"plus the PPO update measured in the training section ({r['update_s']:.1f} s per iteration of "
              f"{r['steps_per_iter']} steps) on the learner" if r["update_s"] is not None
              else "(run the train section too for the training rate, which adds the PPO update)")
    lines += ["", f"Expected, from one actor's {r['per_worker_steps_per_s']:.0f} steps/s, on N nodes of C cores "
              f"(one actor per core), {update}:", "",
              "| nodes x cores | rollout steps/s | training steps/s |", "|---|---|---|"]
    for e in r["expected"]:
        train = "n/a" if e["train_steps_per_s"] is None else f"{e['train_steps_per_s']:.0f}"
        lines.append(f"| {e['nodes']} x {e['cores']} | {e['rollout_steps_per_s']:.0f} | {train} |")
    return lines
