"""``avfleet train`` and ``avfleet eval``: PPO training of the shared policy, and evaluating a checkpoint.

    avfleet train --scenario merge0 --arch attention --timesteps 5000000 --seed 0 --out runs/m0_att_s0
    avfleet train ... --resume                      # continue after a kill, from the last finished iteration
    avfleet eval --scenario merge2 --policy runs/m0_att_s0/policy --episodes 10 --seed 0 --json eval.json
    avfleet eval --scenario merge2 --controller follower-stopper:v_des=12 --episodes 10 --seed 0
"""

from __future__ import annotations

import argparse

from fleet_launch import drivers, fleet_options
from fleet_launch.commandline import add_config_options, config_from_args, parse_sets


def register(sub: argparse._SubParsersAction) -> None:
    from training.config import PPOConfig

    p = sub.add_parser("train", help="train the attention policy or the MLP baseline with PPO")
    add_config_options(p, PPOConfig)
    fleet_options.add_horizon(p)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a scenario field")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate a policy checkpoint or a rule-based controller on a scenario "
                                    "(deterministic, in-process)")
    fleet_options.add_scenario(p)
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--policy", metavar="CKPT", help="checkpoint directory")
    drivers.add_controller(what)
    p.add_argument("--json", metavar="PATH", help="also write the results as JSON (keys of `avfleet baseline`)")
    p.add_argument("--stochastic", action="store_true",
                   help="sample actions instead of the Gaussian mean (batched evaluation)")
    p.add_argument("--batched", action="store_true",
                   help="attention: one batched forward over all AVs (the trainer's path, faster) instead of "
                        "each AV deciding alone from what it hears, as the ROS fleet does (the default)")
    p.add_argument("--pool", type=fleet_options.bounded_int(0), default=20,
                   help="decentralised: controller slots, AVs beyond them left to IDM (default 20, as avfleet run)")
    fleet_options.add_comm(p)
    fleet_options.add_outputs(p)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_eval)


def _env_spec(args):
    from fleet_launch.commandline import CommandError
    from training.envs import EnvSpec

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
    from fleet_contract import report
    from fleet_launch.commandline import CommandError
    from training.config import PPOConfig
    from training.ppo import EPISODE_METRICS, TrainingError, train
    from training.ray_rollout import RayError

    spec = _env_spec(args)
    if "reward" in spec.overrides:
        raise CommandError("give the training reward with --reward, not --set reward=...")
    cfg = config_from_args(PPOConfig, args, env_overrides=spec.overrides)
    try:
        res = train(cfg)
    except (TrainingError, RayError) as e:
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
    from fleet_contract import report
    from fleet_control.comms import CommConfig
    from fleet_launch.commandline import CommandError
    from fleet_policy import ActionSpec, CheckpointError
    from training.evaluate import evaluate
    from training.global_view import load_policy

    fleet_options.check_seeds(args)
    fleet_options.json_path(args.json)
    spec = _env_spec(args)
    if args.controller is not None:
        from fleet_launch.drivers import parse_controller

        if spec.is_toy or args.batched or args.stochastic:
            raise CommandError("a rule-based controller runs on a SUMO scenario, each AV deciding alone "
                               "(no --batched, --stochastic)")
        policy = parse_controller(args.controller)
    else:
        try:
            policy = load_policy(args.policy, expected_spec=spec.feature_names(),
                                 expected_action=ActionSpec(*spec.accel_bounds()))
        except CheckpointError as e:
            raise CommandError(str(e)) from None
    comm = fleet_options.comm_config(args)
    decentralised = (args.controller is not None
                     or policy.arch == "attention" and policy.config.view == "local"
                     and not (spec.is_toy or args.batched or args.stochastic))
    if not decentralised and (comm != CommConfig() or args.pool != 20):
        raise CommandError("--pool and the communication options need the decentralised evaluation "
                           "(a local-view attention policy or a controller, without --batched/--stochastic)")
    if spec.is_toy and (args.sumo_output or args.vs_idm):
        raise CommandError("--sumo-output and --vs-idm need a SUMO scenario")
    sumo_output = fleet_options.output_dir(args.sumo_output, "--sumo-output")
    res = evaluate(policy, spec, args.episodes, args.seed, deterministic=not args.stochastic,
                   progress=not args.no_progress, fleet=(args.pool, comm) if decentralised else None,
                   sumo_output=sumo_output)
    if args.vs_idm:
        fleet_options.compare_with_idm(res, spec.config(), [e["seed"] for e in res["episodes"]], not args.no_progress)
    eps = res["episodes"]
    if args.controller is not None:
        tuned = policy.tuned.get("scenario")
        what = (f"{policy.kind} controller {policy.policy_hash} ({policy.describe()}"
                + (f", tuned on {tuned}" if tuned else "") + ")")
    else:
        view = "global view, " if policy.config.view == "global" else ""
        what = (f"{policy.arch} policy {policy.policy_hash} ({view}trained on {policy.training.get('scenario')}, "
                f"{policy.training.get('steps')} steps)")
    print(f"{what} on {args.scenario}, {args.episodes} episode(s), "
          f"{'stochastic' if args.stochastic else 'deterministic'}, "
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
