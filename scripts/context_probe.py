"""What the leading AV's action becomes as its context grows: how a policy can fail cross-context.

Developer tool: a diagnosis of one policy's cross-context failure; tests/test_context_probe.py checks what the docs say of it.

    .venv/bin/python scripts/context_probe.py --policy checkpoints/flow/merge0_2400k/merge0_attention_s2/policy \\
        --scenario merge2 --seed 1000 --step 300 [--json PATH]

Drives traffic seed --seed with the policy, deterministically (every AV applies its Gaussian mean,
as `avfleet eval --batched` does), for --step steps. Then it takes the AV nearest the exit and
asks the policy for that AV's action (`Policy.act_one`, what a controller node calls) with its
context cut to itself plus the k AVs nearest behind it, for every k up to all of them. A policy
trained where only a few AVs share the road has seen small contexts only; this shows what it
does with the larger ones of another scenario.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True, type=Path)
    ap.add_argument("--scenario", default="merge2")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--step", type=int, default=300, help="control steps to drive before probing")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    import torch

    from fleet_policy import CheckpointError, load_checkpoint
    from merge_scenario import FEATURE_NAMES, MergeSimulation, get_scenario

    torch.set_num_threads(1)
    try:
        policy = load_checkpoint(args.policy)
    except CheckpointError as e:
        sys.exit(f"context_probe: {e}")
    if policy.arch != "attention":
        sys.exit(f"context_probe: {args.policy} is an {policy.arch} policy; only attention decides from a context")
    cfg = get_scenario(args.scenario)
    if not 0 <= args.step < cfg.horizon:
        sys.exit(f"context_probe: --step must be in [0, {cfg.horizon}), got {args.step}")

    env = MergeSimulation(cfg)
    try:
        env.reset(args.seed)
        for _ in range(args.step):
            if env.step(policy.act_observations(env.observations())).done:
                sys.exit(f"context_probe: the episode ended before step {args.step}")
        obs = env.observations()
    finally:
        env.close()
    if not obs:
        sys.exit(f"context_probe: no AV on the road at step {args.step}")

    order = sorted(obs, key=lambda i: obs[i].position)  # nearest the exit first
    lead, behind = obs[order[0]], [obs[i] for i in order[1:]]
    actions = [policy.act_one(lead.features, lead.position, [o.features for o in behind[:k]],
                              [o.position for o in behind[:k]]) for k in range(len(behind) + 1)]
    result = {"policy": str(args.policy), "policy_hash": policy.policy_hash, "trained_on": policy.training.get("scenario"),
              "scenario": args.scenario, "seed": args.seed, "step": args.step, "avs": len(order), "lead_id": order[0],
              "lead_features": dict(zip(FEATURE_NAMES, map(float, lead.features))),
              "accel_by_avs_behind": actions}

    print(f"{args.policy} ({policy.policy_hash}, trained on {result['trained_on']}) on {args.scenario}, "
          f"seed {args.seed}, step {args.step}: {len(order)} AVs on the road")
    print("leading AV " + order[0] + ": " + ", ".join(f"{k} {v:.3f}" for k, v in result["lead_features"].items()))
    print("AVs behind in its context -> its acceleration (m/s^2, clipped to the action bounds)")
    for k, a in enumerate(actions):
        print(f"{k:>4}  {a:+.3f}{'  <- all of them' if k == len(behind) else ''}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
