"""PPOConfig: every setting of a training run, in one dataclass that is also `avfleet train`'s
command line (fleet_launch.commandline.add_config_options generates the options from these fields).
No torch here, so that building the CLI stays fast."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from fleet_control.comms import CommError, check_trainable, parse_comm
from merge_scenario.config import DEFAULT_SCENARIO, NAMED_SCENARIOS
from merge_scenario.reward import REWARDS
from merge_scenario.roadside import DEFAULT_RANGE_M

from .batch_order import MINIBATCH_ORDERS
from .envs import MIX
from .feature_scale import FEATURE_SCALES

# What a run saved before a setting existed was trained with: its saved settings lack the key.
SAVED_BEFORE = {"reward": "flow", "minibatch_order": "random", "ratio": "joint", "action_mean": "linear",
                "feature_scale": "network", "critic": "local", "view": "local", "hears": "avs",
                "roadside_range": DEFAULT_RANGE_M}

# PPO's probability ratio: one per step over all its AVs, or one per AV (policy_loss).
RATIOS = ("joint", "per-agent")
# fleet_policy.config.ACTION_MEANS (not imported: it would import torch; tests/test_design_levers.py checks they match)
ACTION_MEANS = ("linear", "tanh", "idm")
# V(s) of the PPO update: the policy's own value network over the AVs, or a critic over the global state
# (training/global_critic.py), centralised training with decentralised execution.
CRITICS = ("local", "global")
# What the actor reads: each AV its own and its neighbours' observations, or those plus the step's global
# state (training/global_view.py: the centralised upper bound, evaluated in-process only).
# fleet_policy.config.VIEWS (not imported: it would import torch; tests/test_global_view.py checks they match)
VIEWS = ("local", "global")
# What each AV attends to: the AVs it hears (the paper's configuration), or those and the ramp vehicles the
# roadside unit sees (fleet_policy.tokens). fleet_policy.config.HEARS (tests/test_roadside_training.py checks)
HEARS = ("avs", "avs+roadside")

# Training episodes use traffic seeds >= this; evaluations use seeds below it.
TRAIN_SEED_BASE = 100_000_000


def setting(default: Any = None, help: str = "", **cli: Any) -> Any:
    """A PPOConfig field: its default, the help text of its `avfleet train` option, and any other
    argparse keywords (choices, metavar, required); ``cli=False`` keeps it off the command line."""
    kw = {"default_factory": default} if callable(default) else {"default": default}
    return field(**kw, metadata={"help": help, **cli})


class ConfigError(ValueError):
    """An invalid PPOConfig value; ``field`` names it."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f"{field_name}: {message}")
        self.field = field_name
        self.message = message


@dataclass
class PPOConfig:
    """One training run: every setting, its default and its `avfleet train --option` (the CLI is
    generated from these fields). Flow's / the paper's PPO settings are the defaults, but for the update: 3
    epochs of minibatches by width, where Flow runs 10 of random ones (docs/training.md, "Throughput")."""

    scenario: str = setting(DEFAULT_SCENARIO, f"{', '.join(NAMED_SCENARIOS)}, several joined by {MIX} "
                                                "(attention across contexts: each episode one of them, e.g. "
                                                f"merge0{MIX}merge1{MIX}merge2), or 'toy' (a tiny numpy task)")
    arch: str = setting("attention", "the policy network", choices=("attention", "mlp"))
    timesteps: int = setting(5_000_000, "control steps to train for (e.g. 5000000)", required=True)
    seed: int = setting(0, "initial weights, traffic and sampling seeds")
    out: str = setting("runs/train", "run folder: logs, checkpoints, final policy", required=True, metavar="DIR")
    workers: int = setting(2, "rollout processes (0: in this process)")
    ray_address: str | None = setting(None, "run the rollout workers as Ray actors on the cluster at HOST:PORT "
                                      "(the PPO update runs here; docs/training.md, 'On a Ray cluster')",
                                      metavar="HOST:PORT")
    max_rel_pos: int = setting(3, "relative-position edge classes 2K+1", metavar="K")
    edge_dropout: float = setting(0.0, "per step, delete each edge i!=j with probability P", metavar="P")
    comm: str | None = setting(None, "train under a communication model, e.g. 'model=gilbert-elliott,p_gb=0.05,"
                               "p_bg=0.25' or 'loss=0.5,range_m=200' (docs/comms.md)", metavar="SPEC")
    reward: str = setting("demand", "the step reward: 'demand' counts every vehicle of the demand, those waiting "
                          "to enter at 0 m/s; 'flow' is Flow's and the paper's; 'time-spent' penalises the time "
                          "the demand spends in the system, 'distance' pays the distance the network carries it "
                          "(docs/training.md, 'Rewards')", choices=REWARDS)
    init_from: str | None = setting(None, "start from this policy checkpoint's weights, actor and critic (a warm "
                                    "start; the run's checkpoints record its hash)", metavar="CHECKPOINT")
    episodes_per_iter: int = setting(20, "episodes per PPO iteration")
    gamma: float = setting(0.99, "discount")
    gae_lambda: float = setting(0.97, "GAE lambda")
    lr: float = setting(5e-4, "Adam learning rate")
    update_epochs: int = setting(3, "SGD epochs per iteration (Flow: 10)")
    minibatch_steps: int = setting(128, "steps per SGD minibatch")
    minibatch_order: str = setting("by-width", "which steps share a minibatch: 'by-width' groups steps of about one AV "
                                   "count (less padding: docs/training.md, 'Throughput'), 'random' any steps",
                                   choices=MINIBATCH_ORDERS)
    clip_coef: float = setting(0.3, "PPO's ratio clip")
    ratio: str = setting("joint", "PPO's probability ratio: 'joint', one per step (the sum of its AVs' log-ratios), "
                         "or 'per-agent', each AV's own, clipped on its own (MAPPO; docs/training.md, 'Design "
                         "levers')", choices=RATIOS)
    action_mean: str = setting("linear", "the Gaussian's mean: 'linear', the network's output as it is, 'tanh', "
                               "squashed into the action bounds, or 'idm', added to IDM's acceleration from the AV's "
                               "own features within the bounds (a residual on the bounded IDM; attention only); "
                               "recorded in the policy's architecture", choices=ACTION_MEANS)
    feature_scale: str = setting("network", "how the policy normalises the gap features: 'network', as they come "
                                 "(gap / network length), or 'unit', to gap / 100 m (recorded in the policy's "
                                 "observation spec)", choices=FEATURE_SCALES)
    kl_coef_init: float = setting(0.2, "initial coefficient of the adaptive KL penalty")
    kl_target: float = setting(0.02, "KL the adaptive penalty aims at")
    critic: str = setting("local", "V(s) of the update: 'local', the policy's value network (attention over the AVs, "
                          "max-pooled), or 'global', a critic over every vehicle and the queues at the entrances, "
                          "used in training only (docs/training.md, 'The centralised critic')", choices=CRITICS)
    view: str = setting("local", "what the actor reads: 'local', each AV its own and its neighbours' observations "
                        "(what the fleet runs), or 'global', those plus the whole road and the queues at the "
                        "entrances: the centralised upper bound, which runs in-process only (docs/training.md, "
                        "'The centralised upper bound')", choices=VIEWS)
    hears: str = setting("avs", "what each AV's attention reads: 'avs', the AVs it hears (the paper's "
                         "configuration), or 'avs+roadside', those and the ramp vehicles the roadside unit at each "
                         "merge sees, present but never controlled (recorded in the policy's architecture; "
                         "docs/training.md, 'Hearing the roadside unit')", choices=HEARS)
    roadside_range: float = setting(DEFAULT_RANGE_M, "with --hears avs+roadside: the roadside unit sees the ramp "
                                    "vehicles at most M metres from their merge point (avfleet run's "
                                    "--roadside-range has the same default)", metavar="M")
    vf_coef: float = setting(1.0, "value loss coefficient")
    vf_clip: float | None = setting(None, "clip of the value update (RLlib's 10.0 was in return units; the value "
                                    "here is normalised)")
    ent_coef: float = setting(0.0, "entropy bonus coefficient")
    max_grad_norm: float | None = setting(None, "clip the policy gradient's norm")
    norm_adv: bool = setting(True, "normalise advantages per minibatch")
    value_stats_rate: float = setting(0.1, "PopArt: rate of the running return mean/std the value predicts in")
    checkpoint_every: int = setting(10, "write a policy checkpoint every ITERS iterations (the state is saved "
                                    "every one)", metavar="ITERS")
    env_overrides: dict[str, Any] = setting(dict, cli=False)  # scenario fields (--set, --horizon)
    progress: bool = setting(True, "progress bar")
    resume: bool = setting(False, "continue the run in --out from its last finished iteration")
    threads: int = setting(1, "torch threads for the policy's half of the PPO update (the value's half runs "
                           "beside it in rollout worker 0, so on 2 cores 1 is fastest)")
    compile: bool | None = setting(None, "torch.compile the PPO loss (default: on for SUMO scenarios; needs a C++ "
                                   "compiler, falls back to eager)")

    # fields that must match when resuming (the rest may change: timesteps, workers, ray_address, logging, and
    # init_from, whose weights only start a run)
    RESUME_KEYS = ("scenario", "arch", "seed", "max_rel_pos", "edge_dropout", "comm", "reward", "episodes_per_iter",
                   "gamma", "gae_lambda", "lr", "update_epochs", "minibatch_steps", "minibatch_order", "clip_coef",
                   "ratio", "action_mean", "feature_scale", "kl_coef_init", "kl_target", "critic", "view", "hears",
                   "roadside_range", "vf_coef", "vf_clip", "ent_coef", "max_grad_norm", "norm_adv", "value_stats_rate",
                   "env_overrides")

    def __post_init__(self) -> None:
        def need(name: str, ok: bool, what: str) -> None:
            if not ok:
                raise ConfigError(name, f"{what}, got {getattr(self, name)!r}")

        need("arch", self.arch in ("attention", "mlp"), "must be attention or mlp")
        need("arch", not (self.arch == "mlp" and MIX in self.scenario),
             f"cannot train on a mix of scenarios ({self.scenario}): the MLP's input size is fixed by one "
             "scenario's AV count; use attention")
        need("reward", self.reward in REWARDS, f"must be one of {', '.join(REWARDS)}")
        need("minibatch_order", self.minibatch_order in MINIBATCH_ORDERS,
             f"must be one of {', '.join(MINIBATCH_ORDERS)}")
        need("ratio", self.ratio in RATIOS, f"must be one of {', '.join(RATIOS)}")
        need("action_mean", self.action_mean in ACTION_MEANS, f"must be one of {', '.join(ACTION_MEANS)}")
        need("feature_scale", self.feature_scale in FEATURE_SCALES, f"must be one of {', '.join(FEATURE_SCALES)}")
        need("critic", self.critic in CRITICS, f"must be one of {', '.join(CRITICS)}")
        need("view", self.view in VIEWS, f"must be one of {', '.join(VIEWS)}")
        need("view", not (self.view == "global" and self.arch != "attention"), "global needs --arch attention")
        need("hears", self.hears in HEARS, f"must be one of {', '.join(HEARS)}")
        if self.hears != "avs":
            need("hears", self.arch == "attention", "avs+roadside needs --arch attention (the MLP's slots are AVs)")
            need("hears", self.scenario != "toy", "avs+roadside needs a SUMO scenario (the toy road has no ramp)")
            need("hears", self.view == "local", "avs+roadside with --view global: the global view reads the ramp "
                 "already")
        need("roadside_range", math.isfinite(self.roadside_range) and self.roadside_range > 0,
             "must be a finite number of metres > 0")
        need("timesteps", self.timesteps > 0, "must be > 0")
        need("edge_dropout", 0.0 <= self.edge_dropout < 1.0, "must be in [0, 1)")
        need("threads", self.threads >= 1, "must be >= 1")
        need("workers", self.workers >= 0, "must be >= 0")
        need("workers", not (self.ray_address and self.workers == 0), "must be >= 1 with --ray-address")
        need("max_rel_pos", self.max_rel_pos >= 0, "must be >= 0")
        for name in ("episodes_per_iter", "checkpoint_every", "minibatch_steps", "update_epochs"):
            need(name, getattr(self, name) >= 1, "must be >= 1")
        if self.comm:
            need("comm", not self.edge_dropout, "and edge_dropout both mask edges: give one of them")
            try:
                check_trainable(parse_comm(self.comm))
            except CommError as e:
                raise ConfigError("comm", str(e)) from None
        if self.compile is None:
            self.compile = self.scenario != "toy"

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
