"""PPO for the shared AV policy, in CleanRL's style (Wright & Horowitz 2019, §6): this module walks
through one iteration; the objective's terms are in ``objective``.

One iteration:
  1. rollouts: ``episodes_per_iter`` whole episodes in the worker processes, actions sampled from
     the current policy (optionally with edge dropout);
  2. the batch: every control step of those episodes, padded to the largest AV set;
  3. old-policy quantities: the step's joint log-probability (a sum over the AVs present) under
     the Gaussians the workers sampled from, and the value V(s), from one batched pass: the
     attentional value, or with ``--critic global`` the centralised critic's over the step's
     global state (``global_critic``, training only);
  4. GAE(gamma, lambda) per episode; a collision is terminal, the horizon bootstraps with V;
  5. ``update_epochs`` epochs of minibatch SGD (by default each minibatch holds steps of about one
     AV count, ``batch_order.by_width``, so it is padded little) on
         L = L_clip + vf_coef * L_V - ent_coef * H + kl_coef * KL
     where, per step, log-ratio = sum over AVs of (log pi_new - log pi_old), H and KL are sums
     over AVs, and the expectation is the mean over the minibatch's steps (``--ratio per-agent``:
     a ratio per AV instead, ``objective.per_agent_surrogate``). Policy and value share
     no parameter, so L_V's epochs run in rollout worker 0 at the same time as the rest's, on the
     same minibatches (``value_update``): the same update, on both cores;
  6. adaptive KL coefficient (RLlib's rule: x1.5 above 2*kl_target, x0.5 below kl_target/2);
  7. logs (CSV, TensorBoard), trainer state (every iteration, atomically) and policy checkpoints.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field as dataclass_field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fleet_policy import (
    ActionSpec,
    CheckpointError,
    ObservationSpec,
    Policy,
    PolicyConfig,
    read_metadata,
    save_checkpoint,
)
from fleet_policy import distributions as D
from fleet_policy.serialise import HASH_CHARS

from .batch import VEHICLE_BUCKET, Batch, epoch_minibatches, make_batch, pad_batch, width_of
from .batch_order import by_width
from .compiled import Compiled
from .config import SAVED_BEFORE, TRAIN_SEED_BASE, PPOConfig
from .envs import EnvSpec
from .feature_scale import feature_scales
from .global_critic import GlobalCritic, build_critic, global_values
from .global_view import build_policy_net, load_policy
from .objective import POLICY_STATS, compute_gae, policy_loss, update_kl_coef
from .rollout import Job, RolloutPool
from .trajectory import Trajectory
from .value_update import VALUE_PREFIX, apply_result, value_job

STATE_FILE = "trainer_state.pt"
PROGRESS_CSV = "progress.csv"
EPISODES_CSV = "episodes.csv"


# -- pure pieces (tested by hand computation) ------------------------------------------------------
def env_seed(train_seed: int, episode: int) -> int:
    return TRAIN_SEED_BASE + train_seed * 1_000_000 + episode


def sample_seed(train_seed: int, episode: int) -> int:
    return int(np.random.SeedSequence([train_seed, episode, 7]).generate_state(1)[0])


def state_values(net, mb: dict) -> torch.Tensor:
    """V(s) of a minibatch's steps, in return units."""
    return net.value(mb["obs"], mb["pos"], mb["mask"], graph=mb["vf_graph"])


@torch.no_grad()
def old_values(net, b: Batch, value_fn=state_values, bucketed: bool = False, chunk: int = 512,
               critic: str = "local") -> torch.Tensor:
    """V(s) of every step before this iteration's update, in chunks of ``chunk`` steps.

    ``net``: the policy's network, or with ``critic`` 'global' the GlobalCritic. ``value_fn``:
    ``state_values`` (``global_values``), or it as a ``Compiled`` with ``bucketed`` widths (as
    ``epoch_minibatches`` cuts them). The last chunk repeats the last step up to ``chunk`` steps,
    so a compiled ``value_fn`` sees one shape per width whatever the batch's length."""
    values = []
    for s in range(0, len(b), chunk):
        idx = torch.arange(s, s + chunk).clamp(max=len(b) - 1)
        if critic == "global":
            mb = b.global_minibatch(idx, width_of(b.global_counts[idx], bucketed, VEHICLE_BUCKET))
        else:
            mb = b.minibatch(idx, width_of(b.counts[idx], bucketed))
        values.append(value_fn(net, mb)[:len(b) - s])
    return torch.cat(values) if values else torch.zeros(0)


@torch.no_grad()
def bootstrap_values(net, trajs: Sequence[Trajectory], critic: str = "local") -> np.ndarray:
    """V of each episode's state after its last step (0 after a collision); ``net`` as in ``old_values``."""
    out = np.zeros(len(trajs))
    for k, t in enumerate(trajs):
        if t.terminated:
            continue
        if critic == "global":
            g = t.final_global
            v = net.value(torch.from_numpy(g.vehicles)[None], torch.ones(1, len(g.vehicles), dtype=torch.bool),
                          torch.from_numpy(g.scalars)[None])
        else:
            v = net.value(torch.from_numpy(t.final_obs)[None], torch.from_numpy(t.final_pos)[None])
        out[k] = float(v[0])
    return out


# -- logging & state -------------------------------------------------------------------------------
def _atomic_torch_save(obj, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _whole(row: dict, fields: Sequence[str]) -> bool:
    """Whether a CSV row has every field (a kill mid-append leaves a cut last line)."""
    return None not in row and all(row.get(f) is not None for f in fields) and row["iteration"].isdigit()


def remove_partial_writes(out: Path) -> None:
    """What a kill mid-write leaves of the atomic writes: their temporary files and folders."""
    for d in (out, out / "checkpoints"):
        for tmp in d.glob(".*.tmp-*"):
            shutil.rmtree(tmp) if tmp.is_dir() else tmp.unlink()


class CsvLog:
    """Append-only CSV whose rows carry an ``iteration``; truncated to a resumed iteration."""

    def __init__(self, path: Path, fields: Sequence[str], keep_upto: int | None):
        self.path, self.fields = path, list(fields)
        if keep_upto is not None and path.exists():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if _whole(r, self.fields) and int(r["iteration"]) <= keep_upto]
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
# A run on traffic with sampled fields also logs each episode's drawn values (JSON); a run on fixed
# traffic keeps the columns it always had (so the committed runs resume on their own logs).
DRAW_FIELD = "scenario_draw"


def episode_fields(env_spec: EnvSpec) -> list[str]:
    """The columns of a run's episodes.csv."""
    sampled = not env_spec.is_toy and any(c.sampled_fields for c in env_spec.configs())
    return EPISODE_FIELDS + [DRAW_FIELD] if sampled else EPISODE_FIELDS


class TrainingError(RuntimeError):
    """A user-facing problem with a training run (e.g. resuming with other settings)."""


@dataclass
class Run:
    """A training run in progress: what it trains, its counters, and where it writes."""

    cfg: PPOConfig
    out: Path
    env_spec: EnvSpec
    policy: Policy
    optimizer: torch.optim.Optimizer
    pi_params: list
    loss_fn: Compiled
    value_fn: Compiled
    pool: RolloutPool
    progress_log: CsvLog
    episode_log: CsvLog
    writer: Any
    bar: Any
    iteration: int = 0
    global_step: int = 0
    episodes_done: int = 0
    kl_coef: float = 0.0
    wall_before: float = 0.0
    t_start: float = 0.0
    last: dict = dataclass_field(default_factory=dict)
    init_from: dict | None = None
    critic: GlobalCritic | None = None  # --critic global: the centralised critic, not in the policy
    critic_optimizer: torch.optim.Optimizer | None = None

    @property
    def net(self):
        return self.policy.net

    @property
    def value_net(self):
        """Whose V(s) the update uses and trains: the policy's network (its value half), or the critic."""
        return self.net if self.critic is None else self.critic

    @property
    def value_optimizer(self) -> torch.optim.Optimizer:
        return self.optimizer if self.critic is None else self.critic_optimizer

    def training_meta(self) -> dict[str, Any]:
        """The provenance every checkpoint of this run carries."""
        cfg = self.cfg
        return {"scenario": cfg.scenario, "steps": int(self.global_step), "seed": cfg.seed, "algorithm": "ppo",
                "iteration": self.iteration, "reward": cfg.reward, "edge_dropout": cfg.edge_dropout,
                "comm": cfg.comm, "scenario_config": self.env_spec.describe(), "init_from": self.init_from,
                "hyperparameters": {k: cfg.to_dict()[k] for k in PPOConfig.RESUME_KEYS
                                    if k not in ("scenario", "arch", "seed")}}

    def close(self) -> None:
        self.bar.close()
        self.writer.close()
        self.pool.close()


def load_state(cfg: PPOConfig, state_path: Path) -> dict | None:
    """The saved trainer state of ``cfg.out`` if resuming is asked for and allowed, else None;
    a run that exists without --resume, an unreadable state or other settings are refused."""
    if not state_path.exists():
        return None
    out = state_path.parent
    if not cfg.resume:
        raise TrainingError(f"{out} already holds a training run; pass --resume to continue it or pick another --out")
    try:
        state = torch.load(state_path, weights_only=True)
    except Exception as e:  # truncated or foreign file: say so instead of a pickle traceback
        raise TrainingError(f"cannot resume {out}: {state_path} is unreadable ({type(e).__name__}: {e})") from None
    old = {**SAVED_BEFORE, **state["config"]}
    now = cfg.to_dict()
    diff = {k: (old.get(k), now[k]) for k in PPOConfig.RESUME_KEYS if old.get(k) != now[k]}
    if diff:
        raise TrainingError(f"cannot resume {out}: settings differ from the run's: "
                            + ", ".join(f"{k} was {a!r}, now {b!r}" for k, (a, b) in diff.items()))
    return state


def warm_start(policy: Policy, cfg: PPOConfig) -> dict[str, Any]:
    """Load ``cfg.init_from``'s weights into ``policy`` (same architecture and observation, or a
    TrainingError); returns the provenance the run's checkpoints record. The critic comes too, with
    its PopArt statistics (``value_shift``/``value_scale``, buffers every checkpoint holds): the run
    carries them on as a resumed run would, so its first iteration moves them towards the new
    returns with PopArt's output-preserving step (``advantages``) and the critic's values in return
    units are the parent's until its first update; the statistics re-fit a new reward's returns
    within a few iterations."""
    try:
        parent = load_policy(cfg.init_from, expected_spec=policy.obs_spec, expected_action=policy.action_spec)
    except CheckpointError as e:
        raise TrainingError(f"--init-from: {e}") from None
    if parent.config.to_dict() != policy.config.to_dict():
        raise TrainingError(f"--init-from {cfg.init_from}: its network {parent.config.to_dict()} differs from this "
                            f"run's {policy.config.to_dict()}")
    if parent.obs_spec != policy.obs_spec:  # the normalisation comes with the weights
        raise TrainingError(f"--init-from {cfg.init_from}: its observation normalisation {parent.obs_spec.to_dict()} "
                            f"differs from this run's {policy.obs_spec.to_dict()} (--feature-scale)")
    policy.net.load_state_dict(parent.net.state_dict())
    t = parent.training
    return {"path": str(cfg.init_from), "policy_hash": parent.content_hash[:HASH_CHARS],
            "scenario": t.get("scenario"), "steps": t.get("steps"), "reward": t.get("reward", "flow")}


def rollout_pool(cfg: PPOConfig, env_spec: EnvSpec, config_dict: dict, obs_dict: dict, bounds):
    """The rollout workers: local processes, or Ray actors on the cluster at ``cfg.ray_address``."""
    if cfg.ray_address:
        from .ray_rollout import RayRolloutPool

        return RayRolloutPool(cfg.ray_address, env_spec, config_dict, obs_dict, bounds, workers=cfg.workers)
    return RolloutPool(env_spec, config_dict, obs_dict, bounds, workers=cfg.workers)


def open_run(cfg: PPOConfig) -> Run:
    """Start a run in ``cfg.out``, or resume it from its last finished iteration."""
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    state = load_state(cfg, out / STATE_FILE)
    if state is not None:
        remove_partial_writes(out)
    reward = {} if cfg.scenario == "toy" else {"reward": cfg.reward}
    env_spec = EnvSpec(cfg.scenario, dict(cfg.env_overrides) | reward)
    names = env_spec.feature_names()
    try:
        obs_spec = ObservationSpec(names, scale=feature_scales(names, cfg.feature_scale, env_spec))
    except ValueError as e:
        raise TrainingError(f"--feature-scale {cfg.feature_scale}: {e}") from None
    bounds = env_spec.accel_bounds()
    policy_cfg = PolicyConfig(arch=cfg.arch, max_rel_pos=cfg.max_rel_pos, num_rl=env_spec.num_rl(),
                              action_mean=cfg.action_mean, view=cfg.view, hears=cfg.hears)
    out.mkdir(parents=True, exist_ok=True)
    policy = Policy.create(policy_cfg, obs_spec, ActionSpec(*bounds), seed=cfg.seed, build=build_policy_net)
    net = policy.net
    if cfg.action_mean == "idm":
        net.set_idm_base(**env_spec.idm_base())
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, eps=1e-5, fused=True)
    counters = {"kl_coef": cfg.kl_coef_init}
    init_from = warm_start(policy, cfg) if cfg.init_from else None
    critic = critic_optimizer = None
    if cfg.critic == "global":  # its own Adam, as the value half's parameters have theirs in the joint one
        critic = build_critic(cfg.seed)
        critic_optimizer = torch.optim.Adam(critic.parameters(), lr=cfg.lr, eps=1e-5, fused=True)
    if state is not None:
        net.load_state_dict(state["net"])
        optimizer.load_state_dict(state["optimizer"])
        if critic is not None:
            critic.load_state_dict(state["critic"])
            critic_optimizer.load_state_dict(state["critic_optimizer"])
        counters = {"iteration": state["iteration"], "global_step": state["global_step"],
                    "episodes_done": state["episodes_done"], "kl_coef": state["kl_coef"],
                    "wall_before": state["wall_s"]}
    (out / "config.json").write_text(json.dumps({**cfg.to_dict(), "policy": policy_cfg.to_dict(),
                                                 "features": list(obs_spec.feature_names)}, indent=2) + "\n")
    resumed_from = counters.get("iteration") if state is not None else None
    global_step = counters.get("global_step", 0)
    run = Run(
        cfg=cfg, out=out, env_spec=env_spec, policy=policy, optimizer=optimizer,
        pi_params=[p for k, p in net.named_parameters() if not k.startswith(VALUE_PREFIX)],
        loss_fn=Compiled(policy_loss, cfg.compile),
        value_fn=Compiled(global_values if critic is not None else state_values, cfg.compile),
        pool=rollout_pool(cfg, env_spec, policy_cfg.to_dict(), obs_spec.to_dict(), bounds),
        progress_log=CsvLog(out / PROGRESS_CSV, PROGRESS_FIELDS, resumed_from),
        episode_log=CsvLog(out / EPISODES_CSV, episode_fields(env_spec), resumed_from),
        writer=SummaryWriter(str(out / "tb"), purge_step=global_step + 1 if state is not None else None),
        bar=tqdm(total=cfg.timesteps, initial=min(global_step, cfg.timesteps), unit="step", dynamic_ncols=True,
                 disable=not cfg.progress, desc=f"{cfg.arch} {cfg.scenario} s{cfg.seed}"),
        init_from=init_from, critic=critic, critic_optimizer=critic_optimizer, **counters)
    policy.training = run.training_meta()
    if state is not None:
        run.bar.write(f"resuming {out} after iteration {run.iteration} ({run.global_step} steps, "
                      f"{run.episodes_done} episodes)")
    return run


def collect(run: Run) -> list[Trajectory]:
    """1. Rollouts: ``episodes_per_iter`` whole episodes with the current policy, each with its own
    traffic and sampling seed (so the result does not depend on the workers)."""
    cfg, bar = run.cfg, run.bar
    jobs = [Job(episode=e, seed=env_seed(cfg.seed, e), sample_seed=sample_seed(cfg.seed, e),
                deterministic=False, edge_dropout=cfg.edge_dropout, comm=cfg.comm,
                global_state=cfg.critic == "global" or cfg.view == "global", view=cfg.view,
                roadside_range=cfg.roadside_range if cfg.hears != "avs" else None)
            for e in range(run.episodes_done, run.episodes_done + cfg.episodes_per_iter)]
    run.pool.set_weights(run.net.state_dict())
    return run.pool.run(jobs, on_result=lambda t: bar.update(min(t.steps, max(cfg.timesteps - bar.n, 0))))


def old_policy_quantities(run: Run, trajs: Sequence[Trajectory]):
    """2-3. The batch (padded to a bucketed width for compiled code), V(s) of every step and of
    each episode's last state, and the joint log-probability of each step's actions under the
    Gaussians they were drawn from."""
    cfg, net = run.cfg, run.net
    net.eval()
    b = make_batch(trajs)
    b.add_graphs(net)
    widest = width_of(b.counts, bucketed=True)
    if cfg.compile and widest > b.obs.shape[1]:
        b = pad_batch(b, widest)  # compiled code cuts bucketed widths from it
    old_v = old_values(run.value_net, b, run.value_fn, cfg.compile, critic=cfg.critic)
    old_logp = D.joint_log_prob(b.actions, b.old_mean, b.old_lv, b.ctl)
    return b, old_v, old_logp, bootstrap_values(run.value_net, trajs, cfg.critic)


def advantages(run: Run, b: Batch, trajs: Sequence[Trajectory], old_v: torch.Tensor, boot: np.ndarray):
    """4. GAE per episode, and the value targets in the value network's normalised units after
    PopArt has moved its statistics towards this batch's returns (keeping V(s) unchanged; the first
    iteration of a fresh run just takes this batch's statistics: a fresh value net means nothing,
    while a warm start's critic, loaded with its statistics, is moved like any later iteration's;
    a warm start's centralised critic is fresh). Returns the advantages, the normalised targets and
    old values, and how much of the returns' variance the old values explained."""
    cfg, net = run.cfg, run.value_net
    adv, ret = np.zeros(len(b)), np.zeros(len(b))
    v_np = old_v.numpy().astype(np.float64)
    for k, (sl, t) in enumerate(zip(b.episode_slices, trajs)):
        adv[sl], ret[sl] = compute_gae(t.rewards, v_np[sl], boot[k], cfg.gamma, cfg.gae_lambda)
    shift, scale = float(net.value_shift), float(net.value_scale)
    first = run.iteration == 1 and (run.init_from is None or run.critic is not None)
    if first:
        shift, scale = float(ret.mean()), max(float(ret.std()), 1e-3)
    else:
        shift = (1 - cfg.value_stats_rate) * shift + cfg.value_stats_rate * float(ret.mean())
        scale = max((1 - cfg.value_stats_rate) * scale + cfg.value_stats_rate * float(ret.std()), 1e-3)
    net.set_value_normalisation(shift, scale, preserve=not first)
    ret_t = torch.from_numpy((ret - shift) / scale).float()
    explained_var = float(1 - np.var(ret - v_np) / np.var(ret)) if np.var(ret) > 0 else float("nan")
    return torch.from_numpy(adv).float(), ret_t, (old_v - shift) / scale, explained_var


def ppo_epochs(run: Run, b: Batch, old_logp: torch.Tensor, adv: torch.Tensor, old_v: torch.Tensor,
               ret_t: torch.Tensor) -> tuple[dict[str, float], float]:
    """5. ``update_epochs`` epochs of minibatch SGD on the policy's loss, while rollout worker 0
    runs the value's epochs on the same minibatches. Returns the mean statistics and the last
    epoch's mean KL (what the adaptive coefficient follows)."""
    cfg, net, optimizer = run.cfg, run.net, run.optimizer
    net.train()
    seed = int(np.random.SeedSequence([cfg.seed, run.iteration, 11]).generate_state(1)[0])
    gen = torch.Generator().manual_seed(seed)
    n_mb = max(len(b) // cfg.minibatch_steps, 1)  # equal minibatches; the remainder sits out the epoch
    perms = [torch.randperm(len(b), generator=gen) for _ in range(cfg.update_epochs)]
    if cfg.minibatch_order == "by-width":
        perms = [by_width(perm, b.counts, cfg.minibatch_steps, n_mb, gen) for perm in perms]
    perms = torch.stack(perms)
    run.pool.start_value_update(value_job(run.value_net, run.value_optimizer, b, old_v, ret_t, perms, n_mb, cfg))
    kl_coef_t = torch.tensor(run.kl_coef)
    stats_sum = torch.zeros(len(POLICY_STATS))
    last_epoch_kl = torch.zeros(())
    per_step = {**b.tensors(), "old_logp": old_logp, "adv": adv}
    for perm in perms:
        last_epoch_kl = torch.zeros(())
        for mb in policy_minibatches(cfg, b, per_step, perm, n_mb):
            mb_adv = mb["adv"]
            if cfg.norm_adv and len(mb_adv) > 1:
                mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
            loss, st = run.loss_fn(net, mb, mb["old_logp"], mb["old_mean"], mb["old_lv"], mb_adv, kl_coef_t,
                                   cfg.clip_coef, cfg.ent_coef, cfg.ratio)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(run.pi_params, cfg.max_grad_norm)
            optimizer.step()  # the value parameters have no gradient here: Adam leaves them alone
            stats_sum += st
            last_epoch_kl += st[2]
    value_result = run.pool.finish_value_update()
    apply_result(run.value_net, run.value_optimizer, value_result)
    stats = {k: float(v) / (n_mb * cfg.update_epochs) for k, v in zip(POLICY_STATS, stats_sum)}
    stats["value_loss"] = value_result.mean_loss
    return stats, float(last_epoch_kl) / n_mb


def policy_minibatches(cfg: PPOConfig, b: Batch, per_step: dict, perm: torch.Tensor, n_mb: int):
    """One epoch's minibatches of the policy's half; with ``--view global`` each also holds its steps'
    global states, cut to their own most vehicles (as the centralised critic's are)."""
    mbs = epoch_minibatches(per_step, b.counts, perm, cfg.minibatch_steps, n_mb, cfg.compile)
    if cfg.view == "local":
        return mbs
    views = epoch_minibatches(b.global_tensors(), b.global_counts, perm, cfg.minibatch_steps, n_mb, cfg.compile,
                              VEHICLE_BUCKET)
    return (mb | view for mb, view in zip(mbs, views))


def iteration_rows(run: Run, trajs: Sequence[Trajectory], stats: dict, kl_coef_used: float,
                   explained_var: float, wall: float, t_collect: float, t_update: float) -> tuple[dict, list[dict]]:
    """The iteration's progress.csv row and its episodes.csv rows."""
    ep_rows = []
    for t in trajs:
        m = t.metrics
        ep_rows.append({"iteration": run.iteration, "episode": t.episode, "seed": t.seed,
                        "timesteps": run.global_step, "return": m["return"], **{k: m[k] for k in EPISODE_METRICS},
                        "collisions": m["collisions"], "max_avs": m["max_avs"], "steps": t.steps,
                        "worker": t.worker,
                        **({DRAW_FIELD: json.dumps(m[DRAW_FIELD], sort_keys=True)} if DRAW_FIELD in m else {})})
    rets = [r["return"] for r in ep_rows]
    steps = sum(t.steps for t in trajs)
    row = {
        "iteration": run.iteration, "timesteps": run.global_step, "episodes": run.episodes_done,
        "wall_s": round(wall, 2),
        "episode_return_mean": float(np.mean(rets)), "episode_return_min": float(np.min(rets)),
        "episode_return_max": float(np.max(rets)),
        **{k: float(np.mean([r[k] for r in ep_rows])) for k in EPISODE_METRICS},
        "collisions": int(sum(r["collisions"] for r in ep_rows)),
        "max_avs": int(max(r["max_avs"] for r in ep_rows)),
        **stats,
        "kl_coef": kl_coef_used, "explained_variance": explained_var,
        "steps_per_s": steps / (t_collect + t_update), "collect_steps_per_s": steps / t_collect,
        "collect_s": t_collect, "update_s": t_update,
        "env_s": sum(t.env_s for t in trajs), "policy_s": sum(t.policy_s for t in trajs),
    }
    return row, ep_rows


def save_iteration(run: Run, row: dict, ep_rows: list[dict], wall: float) -> None:
    """7. Logs (CSV, TensorBoard), checkpoints, then the trainer state, each written atomically, in
    that order, so a kill at any point resumes from a finished iteration."""
    cfg, policy = run.cfg, run.policy
    policy.training = run.training_meta()
    row["policy_hash"] = policy.policy_hash
    run.episode_log.append(ep_rows)
    run.progress_log.append([row])
    for k in ("episode_return_mean", *EPISODE_METRICS, "collisions", "policy_loss", "value_loss", "entropy",
              "kl", "kl_coef", "approx_kl", "clipfrac", "explained_variance", "steps_per_s", "collect_steps_per_s"):
        run.writer.add_scalar(f"train/{k}", row[k], run.global_step)
    run.writer.flush()
    finished = run.global_step >= cfg.timesteps
    if run.iteration % cfg.checkpoint_every == 0 or finished:
        save_checkpoint(run.out / "checkpoints" / f"iter_{run.iteration:05d}", policy, overwrite=True)
    if finished:
        save_checkpoint(run.out / "policy", policy, overwrite=True)
    _atomic_torch_save({
        "iteration": run.iteration, "global_step": run.global_step, "episodes_done": run.episodes_done,
        "kl_coef": run.kl_coef, "wall_s": wall, "net": run.net.state_dict(),
        "optimizer": run.optimizer.state_dict(), "config": cfg.to_dict(), "policy_hash": row["policy_hash"],
        **({} if run.critic is None else {"critic": run.critic.state_dict(),
                                          "critic_optimizer": run.critic_optimizer.state_dict()}),
    }, run.out / STATE_FILE)


def train(cfg: PPOConfig) -> dict[str, Any]:
    """Run (or resume) one training; returns a summary. Writes everything under ``cfg.out``."""
    run = open_run(cfg)
    run.t_start = time.perf_counter()
    try:
        while run.global_step < cfg.timesteps:
            run.iteration += 1
            t_iter = time.perf_counter()
            trajs = collect(run)
            t_collect = time.perf_counter() - t_iter
            t_upd = time.perf_counter()
            b, old_v, old_logp, boot = old_policy_quantities(run, trajs)
            adv, ret_t, old_v, explained_var = advantages(run, b, trajs, old_v, boot)
            stats, mean_kl = ppo_epochs(run, b, old_logp, adv, old_v, ret_t)
            # 6. adaptive KL coefficient (on the last epoch's mean KL)
            kl_coef_used = run.kl_coef
            run.kl_coef = update_kl_coef(run.kl_coef, mean_kl, cfg.kl_target)
            t_update = time.perf_counter() - t_upd
            run.global_step += sum(t.steps for t in trajs)
            run.episodes_done += len(trajs)
            wall = run.wall_before + time.perf_counter() - run.t_start
            row, ep_rows = iteration_rows(run, trajs, stats, kl_coef_used, explained_var, wall, t_collect, t_update)
            save_iteration(run, row, ep_rows, wall)
            run.last = row
            run.bar.set_postfix(it=run.iteration, ret=f"{row['episode_return_mean']:.1f}",
                                out=f"{row['outflow_veh_per_hour']:.0f}", vsys=f"{row['system_mean_speed']:.2f}",
                                v=f"{row['mean_speed']:.2f}", kl=f"{row['kl']:.3f}", sps=f"{row['steps_per_s']:.0f}")
    finally:
        run.close()
    return summary(run)


def summary(run: Run) -> dict[str, Any]:
    """What `avfleet train` reports: the run's counters, its final policy and its last row."""
    out = run.out
    if not run.last and run.global_step >= run.cfg.timesteps and not (out / "policy").exists():
        run.policy.training = run.training_meta()
        save_checkpoint(out / "policy", run.policy, overwrite=True)
    final_hash = read_metadata(out / "policy")["content_hash"][:HASH_CHARS]
    return {"out": str(out), "iterations": run.iteration, "timesteps": run.global_step,
            "episodes": run.episodes_done, "policy": str(out / "policy"), "policy_hash": final_hash,
            "last": run.last}
