"""A fleet that swaps checkpoints mid-run: the bundled default drives, then another policy from a
chosen step, every controller at that same step.

    .venv/bin/python examples/swap_mid_run.py [--policy checkpoints/flow/merge2_attention_s0] [--at-step 100]

(The `__main__` guard is needed: the fleet starts its controllers from a fork server, which
imports this script again.)
"""

import argparse

from fleet_launch import Fleet


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", default="checkpoints/flow/merge2_attention_s0", help="the checkpoint to swap to")
    ap.add_argument("--at-step", type=int, default=100)
    ap.add_argument("--horizon", type=int, default=200)
    ap.add_argument("--out", default="runs/swap_mid_run")
    args = ap.parse_args()
    # Paced lockstep: the results of an unpaced lockstep run, at no more than 10x real time, so the
    # fleet is still running (step at-step is at least at-step / 10 s away) while the swap is asked.
    with Fleet(scenario="merge2", pool=8, horizon=args.horizon, sync="lockstep", real_time_factor=10,
               out=args.out) as fleet:
        fleet.wait_ready()
        answer = fleet.swap(args.policy, at_step=args.at_step)
        print(f"swap {'accepted' if answer['success'] else 'refused'}: {answer['message'].splitlines()[0]}")
        res = fleet.results()
    for span in res["episodes"][0]["policies"]:
        print(f"policy {span['policy_hash']} drove steps {span['first_step']}-{span['last_step']}")


if __name__ == "__main__":
    main()
