"""PPO for the shared AV policy, in CleanRL's single-file style (Wright & Horowitz 2019, §6).

One iteration:
  1. rollouts: ``episodes_per_iter`` whole episodes in the worker processes, actions sampled from
     the current policy (optionally with edge dropout);
  2. the batch: every control step of those episodes, padded to the largest AV set;
  3. old-policy quantities: the step's joint log-probability (a sum over the AVs present) under
     the Gaussians the workers sampled from, and the attentional value V(s), from one batched pass;
  4. GAE(gamma, lambda) per episode; a collision is terminal, the horizon bootstraps with V;
  5. ``update_epochs`` epochs of minibatch SGD on
         L = L_clip + vf_coef * L_V - ent_coef * H + kl_coef * KL
     where, per step, log-ratio = sum over AVs of (log pi_new - log pi_old), H and KL are sums
     over AVs, and the expectation is the mean over the minibatch's steps. Policy and value share
     no parameter, so L_V's epochs run in rollout worker 0 at the same time as the rest's, on the
     same minibatches (``value_update``): the same update, on both cores;
  6. adaptive KL coefficient (RLlib's rule: x1.5 above 2*kl_target, x0.5 below kl_target/2);
  7. logs (CSV, TensorBoard), trainer state (every iteration, atomically) and policy checkpoints.
"""

from __future__ import annotations

import csv
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fleet_policy import ActionSpec, ObservationSpec, Policy, PolicyConfig, save_checkpoint
from fleet_policy import distributions as D

from .batch import Batch, epoch_minibatches, make_batch, pad_batch, width_of
from .compiled import Compiled
from .config import PPOConfig
from .envs import EnvSpec
from .rollout import Job, RolloutPool
from .trajectory import Trajectory
from .value_update import VALUE_PREFIX, apply_result, value_job

TRAIN_SEED_BASE = 100_000_000  # training episodes use env seeds >= this; evaluate on seeds below it
STATE_FILE = "trainer_state.pt"
PROGRESS_CSV = "progress.csv"
EPISODES_CSV = "episodes.csv"


# -- pure pieces (tested by hand computation) ------------------------------------------------------
def env_seed(train_seed: int, episode: int) -> int:
    return TRAIN_SEED_BASE + train_seed * 1_000_000 + episode


def sample_seed(train_seed: int, episode: int) -> int:
    return int(np.random.SeedSequence([train_seed, episode, 7]).generate_state(1)[0])


def compute_gae(rewards: np.ndarray, values: np.ndarray, bootstrap: float, gamma: float, lam: float):
    """Advantages and returns of one episode: A_t = sum_l (gamma*lam)^l delta_{t+l}."""
    T = len(rewards)
    adv = np.zeros(T, np.float64)
    last = 0.0
    for t in reversed(range(T)):
        next_v = values[t + 1] if t + 1 < T else bootstrap
        delta = rewards[t] + gamma * next_v - values[t]
        last = delta + gamma * lam * last
        adv[t] = last
    return adv, adv + values


def clipped_surrogate_loss(ratio: torch.Tensor, adv: torch.Tensor, clip: float) -> torch.Tensor:
    """L_clip = -E[min(r A, clip(r, 1-eps, 1+eps) A)]."""
    return -torch.min(ratio * adv, torch.clamp(ratio, 1 - clip, 1 + clip) * adv).mean()


def update_kl_coef(kl_coef: float, kl: float, target: float) -> float:
    if kl > 2.0 * target:
        return kl_coef * 1.5
    if kl < 0.5 * target:
        return kl_coef * 0.5
    return kl_coef


def policy_loss(net, mb: dict, old_logp, old_mean, old_lv, adv, kl_coef, clip_coef: float, ent_coef: float):
    """The policy's half of the PPO objective on one minibatch: L_pi = L_clip - ent_coef * H + kl_coef * KL;
    returns (loss, stats). Per step, the log-ratio, entropy and KL are sums over the AVs the policy
    controls; the mean is over steps. The value's half, vf_coef * L_V, is ``value_update.critic_loss``."""
    out = net(mb["obs"], mb["pos"], mb["mask"], mb["edges"], graph=mb["pi_graph"])
    new_logp = D.joint_log_prob(mb["actions"], out.mean, out.log_var, mb["ctl"])  # sum over AVs
    logratio = new_logp - old_logp
    ratio = logratio.exp()
    pg_loss = clipped_surrogate_loss(ratio, adv, clip_coef)
    entropy = D.joint_entropy(out.log_var, mb["ctl"]).mean()
    kl = D.joint_kl(old_mean, old_lv, out.mean, out.log_var, mb["ctl"]).mean()
    loss = pg_loss - ent_coef * entropy + kl_coef * kl
    with torch.no_grad():
        approx_kl = ((ratio - 1) - logratio).mean()
        clipfrac = ((ratio - 1).abs() > clip_coef).float().mean()
    return loss, torch.stack([pg_loss.detach(), entropy.detach(), kl.detach(), approx_kl, clipfrac])


POLICY_STATS = ("policy_loss", "entropy", "kl", "approx_kl", "clipfrac")


def state_values(net, mb: dict) -> torch.Tensor:
    """V(s) of a minibatch's steps, in return units."""
    return net.value(mb["obs"], mb["pos"], mb["mask"], graph=mb["vf_graph"])


@torch.no_grad()
def old_values(net, b: Batch, value_fn=state_values, bucketed: bool = False, chunk: int = 512) -> torch.Tensor:
    """V(s) of every step before this iteration's update, in chunks of ``chunk`` steps.

    ``value_fn``: ``state_values``, or it as a ``Compiled`` with ``bucketed`` widths (as
    ``epoch_minibatches`` cuts them). The last chunk repeats the last step up to ``chunk`` steps,
    so a compiled ``value_fn`` sees one shape per width whatever the batch's length."""
    values = []
    for s in range(0, len(b), chunk):
        idx = torch.arange(s, s + chunk).clamp(max=len(b) - 1)
        mb = b.minibatch(idx, width_of(b.counts[idx], bucketed))
        values.append(value_fn(net, mb)[:len(b) - s])
    return torch.cat(values) if values else torch.zeros(0)


@torch.no_grad()
def bootstrap_values(net, trajs: Sequence[Trajectory]) -> np.ndarray:
    out = np.zeros(len(trajs))
    for k, t in enumerate(trajs):
        if not t.terminated:
            out[k] = float(net.value(torch.from_numpy(t.final_obs)[None], torch.from_numpy(t.final_pos)[None])[0])
    return out


# -- logging & state -------------------------------------------------------------------------------
def _atomic_torch_save(obj, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class CsvLog:
    """Append-only CSV whose rows carry an ``iteration``; truncated to a resumed iteration."""

    def __init__(self, path: Path, fields: Sequence[str], keep_upto: int | None):
        self.path, self.fields = path, list(fields)
        if keep_upto is not None and path.exists():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["iteration"]) <= keep_upto]
            self._rewrite(rows)
        elif not path.exists() or keep_upto is None:
            self._rewrite([])

    def _rewrite(self, rows) -> None:
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, self.fields, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
        os.replace(tmp, self.path)

    def append(self, rows: Sequence[dict]) -> None:
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, self.fields, extrasaction="ignore")
            w.writerows(rows)
            f.flush()
            os.fsync(f.fileno())


# The episode metrics each iteration logs (their mean over the iteration's episodes), demand first.
EPISODE_METRICS = ["outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_waiting", "mean_delay_s",
                   "mean_speed"]
PROGRESS_FIELDS = ["iteration", "timesteps", "episodes", "wall_s", "episode_return_mean", "episode_return_min",
                   "episode_return_max", *EPISODE_METRICS, "collisions", "max_avs",
                   "policy_loss", "value_loss", "entropy", "kl", "kl_coef", "approx_kl", "clipfrac",
                   "explained_variance", "steps_per_s", "collect_steps_per_s", "collect_s", "update_s",
                   "env_s", "policy_s", "policy_hash"]
EPISODE_FIELDS = ["iteration", "episode", "seed", "timesteps", "return", *EPISODE_METRICS,
                  "collisions", "max_avs", "steps", "worker"]


class TrainingError(RuntimeError):
    """A user-facing problem with a training run (e.g. resuming with other settings)."""


def train(cfg: PPOConfig) -> dict[str, Any]:
    """Run (or resume) one training; returns a summary. Writes everything under ``cfg.out``."""
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    state_path = out / STATE_FILE
    reward = {} if cfg.scenario == "toy" else {"reward": cfg.reward}
    env_spec = EnvSpec(cfg.scenario, dict(cfg.env_overrides) | reward)
    obs_spec = ObservationSpec(env_spec.feature_names())
    lo, hi = env_spec.accel_bounds()
    policy_cfg = PolicyConfig(arch=cfg.arch, max_rel_pos=cfg.max_rel_pos, num_rl=env_spec.num_rl())
    training_meta = lambda it, steps: {  # noqa: E731
        "scenario": cfg.scenario, "steps": int(steps), "seed": cfg.seed, "algorithm": "ppo", "iteration": it,
        "reward": cfg.reward,
        "edge_dropout": cfg.edge_dropout, "comm": cfg.comm, "scenario_config": env_spec.describe(),
        "hyperparameters": {k: cfg.to_dict()[k] for k in PPOConfig.RESUME_KEYS
                            if k not in ("scenario", "arch", "seed")},
    }

    # ---- start or resume ----
    iteration, global_step, episodes_done, kl_coef, wall_before = 0, 0, 0, cfg.kl_coef_init, 0.0
    state = None
    if state_path.exists():
        if not cfg.resume:
            raise TrainingError(f"{out} already holds a training run; pass --resume to continue it "
                                "or pick another --out")
        try:
            state = torch.load(state_path, weights_only=True)
        except Exception as e:  # truncated or foreign file: say so instead of a pickle traceback
            raise TrainingError(f"cannot resume {out}: {state_path} is unreadable ({type(e).__name__}: {e})") from None
        old = {"reward": "flow", **state["config"]}  # runs saved before rewards were selectable used Flow's
        diff = {k: (old.get(k), cfg.to_dict()[k]) for k in PPOConfig.RESUME_KEYS if old.get(k) != cfg.to_dict()[k]}
        if diff:
            raise TrainingError(f"cannot resume {out}: settings differ from the run's: "
                                + ", ".join(f"{k} was {a!r}, now {b!r}" for k, (a, b) in diff.items()))
    out.mkdir(parents=True, exist_ok=True)
    policy = Policy.create(policy_cfg, obs_spec, ActionSpec(lo, hi), seed=cfg.seed,
                           training=training_meta(0, 0))
    net = policy.net
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, eps=1e-5, fused=True)
    pi_params = [p for k, p in net.named_parameters() if not k.startswith(VALUE_PREFIX)]
    loss_fn = Compiled(policy_loss, cfg.compile)
    value_fn = Compiled(state_values, cfg.compile)
    if state is not None:
        net.load_state_dict(state["net"])
        optimizer.load_state_dict(state["optimizer"])
        iteration, global_step, episodes_done = state["iteration"], state["global_step"], state["episodes_done"]
        kl_coef, wall_before = state["kl_coef"], state["wall_s"]
        policy.training = training_meta(iteration, global_step)
    (out / "config.json").write_text(json.dumps({**cfg.to_dict(), "policy": policy_cfg.to_dict(),
                                                 "features": list(obs_spec.feature_names)}, indent=2) + "\n")
    resumed_from = iteration if state is not None else None
    progress_log = CsvLog(out / PROGRESS_CSV, PROGRESS_FIELDS, resumed_from)
    episode_log = CsvLog(out / EPISODES_CSV, EPISODE_FIELDS, resumed_from)
    writer = SummaryWriter(str(out / "tb"), purge_step=global_step + 1 if state is not None else None)

    pool = RolloutPool(env_spec, policy_cfg.to_dict(), obs_spec.to_dict(), (lo, hi), workers=cfg.workers)
    bar = tqdm(total=cfg.timesteps, initial=min(global_step, cfg.timesteps), unit="step", dynamic_ncols=True,
               disable=not cfg.progress, desc=f"{cfg.arch} {cfg.scenario} s{cfg.seed}")
    if state is not None:
        bar.write(f"resuming {out} after iteration {iteration} ({global_step} steps, {episodes_done} episodes)")
    t_start = time.perf_counter()
    last = {}
    try:
        while global_step < cfg.timesteps:
            iteration += 1
            t_iter = time.perf_counter()
            # 1. rollouts --------------------------------------------------------------------
            jobs = [Job(episode=e, seed=env_seed(cfg.seed, e), sample_seed=sample_seed(cfg.seed, e),
                        deterministic=False, edge_dropout=cfg.edge_dropout, comm=cfg.comm)
                    for e in range(episodes_done, episodes_done + cfg.episodes_per_iter)]
            pool.set_weights(net.state_dict())
            trajs = pool.run(jobs, on_result=lambda t: bar.update(min(t.steps, max(cfg.timesteps - bar.n, 0))))
            t_collect = time.perf_counter() - t_iter
            iter_steps = sum(t.steps for t in trajs)

            # 2-3. batch and old-policy quantities ------------------------------------------
            t_upd = time.perf_counter()
            net.eval()
            b = make_batch(trajs)
            b.add_graphs(net)
            widest = width_of(b.counts, bucketed=True)
            if cfg.compile and widest > b.obs.shape[1]:
                b = pad_batch(b, widest)  # compiled code cuts bucketed widths from it
            old_v = old_values(net, b, value_fn, cfg.compile)
            # the joint log-probability of each step's actions under the Gaussians they were drawn from
            old_logp = D.joint_log_prob(b.actions, b.old_mean, b.old_lv, b.ctl)
            boot = bootstrap_values(net, trajs)

            # 4. GAE per episode ------------------------------------------------------------
            adv = np.zeros(len(b))
            ret = np.zeros(len(b))
            v_np = old_v.numpy().astype(np.float64)
            for k, (sl, t) in enumerate(zip(b.episode_slices, trajs)):
                adv[sl], ret[sl] = compute_gae(t.rewards, v_np[sl], boot[k], cfg.gamma, cfg.gae_lambda)
            adv_t = torch.from_numpy(adv).float()
            # PopArt: move the value statistics towards this batch's returns, keeping V(s) unchanged
            # (the first iteration just takes this batch's statistics: a fresh value net means nothing)
            shift, scale = float(net.value_shift), float(net.value_scale)
            first = iteration == 1
            if first:
                shift, scale = float(ret.mean()), max(float(ret.std()), 1e-3)
            else:
                shift = (1 - cfg.value_stats_rate) * shift + cfg.value_stats_rate * float(ret.mean())
                scale = max((1 - cfg.value_stats_rate) * scale + cfg.value_stats_rate * float(ret.std()), 1e-3)
            net.set_value_normalisation(shift, scale, preserve=not first)
            ret_t = torch.from_numpy((ret - shift) / scale).float()
            old_v = (old_v - shift) / scale

            # 5. PPO epochs ------------------------------------------------------------------
            net.train()
            seed = int(np.random.SeedSequence([cfg.seed, iteration, 11]).generate_state(1)[0])
            gen = torch.Generator().manual_seed(seed)
            n_mb = max(len(b) // cfg.minibatch_steps, 1)  # equal minibatches; the remainder sits out the epoch
            perms = torch.stack([torch.randperm(len(b), generator=gen) for _ in range(cfg.update_epochs)])
            # The value's epochs run in rollout worker 0 meanwhile, on the same minibatches (value_update)
            pool.start_value_update(value_job(net, optimizer, b, old_v, ret_t, perms, n_mb, cfg))
            kl_coef_t = torch.tensor(kl_coef)
            stats_sum = torch.zeros(len(POLICY_STATS))
            last_epoch_kl = torch.zeros(())
            per_step = {**b.tensors(), "old_logp": old_logp, "adv": adv_t}
            for perm in perms:
                last_epoch_kl = torch.zeros(())
                for mb in epoch_minibatches(per_step, b.counts, perm, cfg.minibatch_steps, n_mb, cfg.compile):
                    mb_adv = mb["adv"]
                    if cfg.norm_adv and len(mb_adv) > 1:
                        mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                    args = (net, mb, mb["old_logp"], mb["old_mean"], mb["old_lv"], mb_adv, kl_coef_t,
                            cfg.clip_coef, cfg.ent_coef)
                    loss, st = loss_fn(*args)
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    if cfg.max_grad_norm is not None:
                        torch.nn.utils.clip_grad_norm_(pi_params, cfg.max_grad_norm)
                    optimizer.step()  # the value parameters have no gradient here: Adam leaves them alone
                    stats_sum += st
                    last_epoch_kl += st[2]
            value_result = pool.finish_value_update()
            apply_result(net, optimizer, value_result)
            stats = {k: float(v) / (n_mb * cfg.update_epochs) for k, v in zip(POLICY_STATS, stats_sum)}
            stats["value_loss"] = value_result.mean_loss

            # 6. adaptive KL coefficient (on the last epoch's mean KL) ----------------------
            mean_kl = float(last_epoch_kl) / n_mb
            kl_coef_used = kl_coef
            kl_coef = update_kl_coef(kl_coef, mean_kl, cfg.kl_target)
            t_update = time.perf_counter() - t_upd

            # 7. logs, state, checkpoints ----------------------------------------------------
            global_step += iter_steps
            episodes_done += len(trajs)
            wall = wall_before + time.perf_counter() - t_start
            explained_var = float(1 - np.var(ret - v_np) / np.var(ret)) if np.var(ret) > 0 else float("nan")
            ep_rows = []
            for t in trajs:
                m = t.metrics
                ep_rows.append({"iteration": iteration, "episode": t.episode, "seed": t.seed, "timesteps": global_step,
                                "return": m["return"], **{k: m[k] for k in EPISODE_METRICS},
                                "collisions": m["collisions"], "max_avs": m["max_avs"], "steps": t.steps,
                                "worker": t.worker})
            rets = [r["return"] for r in ep_rows]
            row = {
                "iteration": iteration, "timesteps": global_step, "episodes": episodes_done, "wall_s": round(wall, 2),
                "episode_return_mean": float(np.mean(rets)), "episode_return_min": float(np.min(rets)),
                "episode_return_max": float(np.max(rets)),
                **{k: float(np.mean([r[k] for r in ep_rows])) for k in EPISODE_METRICS},
                "collisions": int(sum(r["collisions"] for r in ep_rows)),
                "max_avs": int(max(r["max_avs"] for r in ep_rows)),
                **stats,
                "kl_coef": kl_coef_used, "explained_variance": explained_var,
                "steps_per_s": iter_steps / (t_collect + t_update), "collect_steps_per_s": iter_steps / t_collect,
                "collect_s": t_collect, "update_s": t_update,
                "env_s": sum(t.env_s for t in trajs), "policy_s": sum(t.policy_s for t in trajs),
            }
            periodic = iteration % cfg.checkpoint_every == 0
            finished = global_step >= cfg.timesteps
            policy.training = training_meta(iteration, global_step)
            row["policy_hash"] = policy.policy_hash
            episode_log.append(ep_rows)
            progress_log.append([row])
            for k in ("episode_return_mean", *EPISODE_METRICS, "collisions", "policy_loss",
                      "value_loss", "entropy", "kl", "kl_coef", "approx_kl", "clipfrac", "explained_variance",
                      "steps_per_s", "collect_steps_per_s"):
                writer.add_scalar(f"train/{k}", row[k], global_step)
            writer.flush()
            if periodic or finished:
                save_checkpoint(out / "checkpoints" / f"iter_{iteration:05d}", policy, overwrite=True)
            if finished:
                save_checkpoint(out / "policy", policy, overwrite=True)
            _atomic_torch_save({
                "iteration": iteration, "global_step": global_step, "episodes_done": episodes_done,
                "kl_coef": kl_coef, "wall_s": wall, "net": net.state_dict(), "optimizer": optimizer.state_dict(),
                "config": cfg.to_dict(), "policy_hash": row["policy_hash"],
            }, state_path)
            last = row
            bar.set_postfix(it=iteration, ret=f"{row['episode_return_mean']:.1f}",
                            out=f"{row['outflow_veh_per_hour']:.0f}",
                            vsys=f"{row['system_mean_speed']:.2f}", v=f"{row['mean_speed']:.2f}",
                            kl=f"{row['kl']:.3f}", sps=f"{row['steps_per_s']:.0f}")
    finally:
        bar.close()
        writer.close()
        pool.close()
    if not last and global_step >= cfg.timesteps and not (out / "policy").exists():
        policy.training = training_meta(iteration, global_step)
        save_checkpoint(out / "policy", policy, overwrite=True)
    from fleet_policy import read_metadata
    from fleet_policy.serialise import HASH_CHARS

    final_hash = read_metadata(out / "policy")["content_hash"][:HASH_CHARS]
    return {"out": str(out), "iterations": iteration, "timesteps": global_step, "episodes": episodes_done,
            "policy": str(out / "policy"), "policy_hash": final_hash, "last": last}
