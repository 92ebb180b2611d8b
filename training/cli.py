"""``avfleet train`` and ``avfleet eval``: PPO training of the shared policy, and evaluating a checkpoint.

    avfleet train --scenario merge0 --arch attention --timesteps 5000000 --seed 0 --out runs/m0_att_s0
    avfleet train ... --resume                      # continue after a kill, from the last finished iteration
    avfleet eval --scenario merge2 --policy runs/m0_att_s0/policy --episodes 10 --seed 0 --json eval.json
"""

from __future__ import annotations

import argparse
import json

from avfleet import fleet_options
from avfleet.cli import parse_sets
from sumo_bridge_node.scenario.reward import REWARDS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the attention policy or the MLP baseline with PPO")
    p.add_argument("--scenario", default="merge0", help="merge0, merge1, merge2 (or 'toy': a tiny numpy task)")
    p.add_argument("--arch", choices=["attention", "mlp"], default="attention")
    p.add_argument("--timesteps", type=int, required=True, help="control steps to train for (e.g. 5000000)")
    p.add_argument("--seed", type=int, default=0, help="initial weights, traffic and sampling seeds (default 0)")
    p.add_argument("--out", required=True, metavar="DIR", help="run folder: logs, checkpoints, final policy")
    p.add_argument("--workers", type=int, default=2, help="rollout processes (default 2; 0 = in this process)")
    p.add_argument("--max-rel-pos", type=int, default=3, metavar="K", help="edge classes 2K+1 (default 3)")
    p.add_argument("--edge-dropout", type=float, default=0.0, metavar="P",
                   help="per step, delete each edge i!=j with probability P (default 0)")
    p.add_argument("--comm", metavar="SPEC",
                   help="train under a communication model, e.g. 'model=gilbert-elliott,p_gb=0.05,p_bg=0.25' "
                        "or 'loss=0.5,range_m=200' (loss models and range; see docs/comms.md)")
    p.add_argument("--reward", choices=REWARDS, default="demand",
                   help="the step reward: 'demand' (default) counts every vehicle of the demand, those waiting "
                        "to enter at 0 m/s; 'flow' is Flow's and the paper's (docs/training.md, 'Rewards')")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last finished iteration")
    p.add_argument("--episodes-per-iter", type=int, default=20, help="episodes per PPO iteration (default 20)")
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--minibatch-steps", type=int, default=128, help="steps per SGD minibatch (default 128, Flow's)")
    p.add_argument("--update-epochs", type=int, default=10, help="SGD epochs per iteration (default 10, Flow's)")
    p.add_argument("--ent-coef", type=float, default=0.0, help="entropy bonus coefficient (default 0, as Flow)")
    p.add_argument("--kl-target", type=float, default=0.02)
    p.add_argument("--checkpoint-every", type=int, default=10, metavar="ITERS",
                   help="write a policy checkpoint every ITERS iterations (default 10; state is saved every one)")
    p.add_argument("--horizon", type=int, default=None, help="control steps per episode (default: the scenario's)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a scenario field")
    p.add_argument("--compile", dest="compile", action="store_true", default=None,
                   help="torch.compile the PPO loss (default: on for SUMO scenarios)")
    p.add_argument("--no-compile", dest="compile", action="store_false")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads for the policy's half of the PPO update (default 1; the value's half "
                        "runs beside it in rollout worker 0, so on 2 cores 1 is fastest and more threads are slower)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate a policy checkpoint on a scenario (deterministic, in-process)")
    p.add_argument("--scenario", default="merge0")
    p.add_argument("--policy", required=True, metavar="CKPT", help="checkpoint directory")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seed", type=int, default=0, help="SUMO seed of the first episode; episode i uses seed+i")
    p.add_argument("--json", metavar="PATH", help="also write the results as JSON (keys of `avfleet baseline`)")
    p.add_argument("--stochastic", action="store_true",
                   help="sample actions instead of the Gaussian mean (batched evaluation)")
    p.add_argument("--batched", action="store_true",
                   help="attention: one batched forward over all AVs (the trainer's path, faster) instead of "
                        "each AV deciding alone from what it hears, as the ROS fleet does (the default)")
    p.add_argument("--pool", type=int, default=20,
                   help="decentralised: controller slots, AVs beyond them left to IDM (default 20, as avfleet run)")
    fleet_options.add_comm(p)
    p.add_argument("--horizon", type=int, default=None)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    fleet_options.add_outputs(p)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_eval)


def _env_spec(args):
    from avfleet.cli import CommandError

    from .envs import EnvSpec

    overrides = parse_sets(args.set)
    if args.horizon is not None:
        overrides["horizon"] = args.horizon
    spec = EnvSpec(args.scenario, overrides)
    try:
        spec.feature_names()
        spec.describe()
    except (ValueError, TypeError) as e:  # ScenarioError is a ValueError
        raise CommandError(str(e)) from None
    return spec


def cmd_train(args: argparse.Namespace) -> int:
    from avfleet import report
    from avfleet.cli import CommandError

    from .ppo import EPISODE_METRICS, PPOConfig, TrainingError, train

    if args.timesteps <= 0:
        raise CommandError(f"--timesteps must be > 0, got {args.timesteps}")
    if not 0.0 <= args.edge_dropout < 1.0:
        raise CommandError(f"--edge-dropout must be in [0, 1), got {args.edge_dropout}")
    if args.comm:
        from av_agent_node.comms import CommError, check_trainable, parse_comm

        if args.edge_dropout:
            raise CommandError("--comm and --edge-dropout both mask edges: give one of them")
        try:
            check_trainable(parse_comm(args.comm))
        except CommError as e:
            raise CommandError(f"--comm: {e}") from None
    if args.threads is not None and args.threads < 1:
        raise CommandError(f"--threads must be >= 1, got {args.threads}")
    if args.workers < 0:
        raise CommandError(f"--workers must be >= 0, got {args.workers}")
    if args.max_rel_pos < 0:
        raise CommandError(f"--max-rel-pos must be >= 0, got {args.max_rel_pos}")
    if min(args.episodes_per_iter, args.checkpoint_every, args.minibatch_steps, args.update_epochs) < 1:
        raise CommandError("--episodes-per-iter, --checkpoint-every, --minibatch-steps and --update-epochs must be >= 1")
    spec = _env_spec(args)
    if "reward" in spec.overrides:
        raise CommandError("give the training reward with --reward, not --set reward=...")
    cfg = PPOConfig(
        scenario=args.scenario, arch=args.arch, timesteps=args.timesteps, seed=args.seed, out=args.out,
        workers=args.workers, max_rel_pos=args.max_rel_pos, edge_dropout=args.edge_dropout, comm=args.comm,
        reward=args.reward,
        episodes_per_iter=args.episodes_per_iter, lr=args.lr, minibatch_steps=args.minibatch_steps,
        update_epochs=args.update_epochs, ent_coef=args.ent_coef, kl_target=args.kl_target,
        checkpoint_every=args.checkpoint_every, env_overrides=spec.overrides, progress=not args.no_progress,
        resume=args.resume, threads=args.threads, compile=(not spec.is_toy) if args.compile is None else args.compile,
    )
    try:
        res = train(cfg)
    except TrainingError as e:
        raise CommandError(str(e)) from None
    last = res["last"]
    print(f"trained {args.arch} on {args.scenario}: {res['timesteps']} steps, {res['iterations']} iterations, "
          f"{res['episodes']} episodes")
    if last:
        print(report.format_table(
            ["iteration", "steps", f"return ({args.reward})", *(report.LABELS[k] for k in EPISODE_METRICS),
             "collisions", "steps/s"],
            [(last["iteration"], last["timesteps"], last["episode_return_mean"], *(last[k] for k in EPISODE_METRICS),
              last["collisions"], last["steps_per_s"])]))
    print(f"policy {res['policy_hash']} -> {res['policy']}")
    print(f"logs: {args.out}/progress.csv, {args.out}/episodes.csv, tensorboard --logdir {args.out}/tb")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from av_agent_node.comms import CommConfig
    from av_agent_node.policy import ActionSpec, CheckpointError, load_checkpoint
    from avfleet import report
    from avfleet.cli import CommandError

    from .evaluate import evaluate

    if args.episodes < 1:
        raise CommandError(f"--episodes must be >= 1, got {args.episodes}")
    if not 0 <= args.seed <= 2**31 - 1 - args.episodes:
        raise CommandError(f"--seed must be in [0, 2^31 - 1 - episodes], got {args.seed}")
    spec = _env_spec(args)
    try:
        policy = load_checkpoint(args.policy, expected_spec=spec.feature_names(),
                                 expected_action=ActionSpec(*spec.accel_bounds()))
    except CheckpointError as e:
        raise CommandError(str(e)) from None
    comm = fleet_options.comm_config(args)
    decentralised = policy.arch == "attention" and not (spec.is_toy or args.batched or args.stochastic)
    if not decentralised and (comm != CommConfig() or args.pool != 20):
        raise CommandError("--pool and the communication options need the decentralised evaluation "
                           "(an attention policy, without --batched/--stochastic)")
    if args.pool < 0:
        raise CommandError(f"--pool must be >= 0, got {args.pool}")
    if spec.is_toy and (args.sumo_output or args.vs_idm):
        raise CommandError("--sumo-output and --vs-idm need a SUMO scenario")
    sumo_output = fleet_options.output_dir(args.sumo_output, "--sumo-output")
    res = evaluate(policy, spec, args.episodes, args.seed, deterministic=not args.stochastic,
                   progress=not args.no_progress, fleet=(args.pool, comm) if decentralised else None,
                   sumo_output=sumo_output)
    if args.vs_idm:
        fleet_options.compare_with_idm(res, spec.config(), [e["seed"] for e in res["episodes"]], not args.no_progress)
    eps = res["episodes"]
    trained = policy.training.get("scenario")
    print(f"{policy.arch} policy {policy.policy_hash} (trained on {trained}, {policy.training.get('steps')} steps) "
          f"on {args.scenario}, {args.episodes} episode(s), {'stochastic' if args.stochastic else 'deterministic'}, "
          f"{res['evaluation']}" + (f" (pool {args.pool}; comms: {comm.describe()})" if decentralised else ""))
    print(report.episode_table(eps))
    print(report.ci_line(res))
    if args.vs_idm:
        print(report.ratio_line(res, res["idm"]))
    if sumo_output is not None:
        print(f"SUMO outputs under {sumo_output}/ (summary.xml, tripinfo.xml, fcd.xml per episode)")
    if args.json:
        report.write_json(args.json, res)
    return 0
