#!/usr/bin/env python
"""One PPO minibatch step (forward, backward, Adam) of the merge2 attention network, timed.

    .venv/bin/python scripts/bench_ppo_step.py [--widths 4,8,12] [--steps 128] [--eager]

Random observations, 128 steps per minibatch (Flow's setting), padded to each agent width in
turn, one torch thread, compiled loss as the trainer runs it (``--eager``: without
torch.compile). Prints milliseconds per minibatch step; docs/training.md quotes it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--widths", default="4,8,12")
    ap.add_argument("--steps", type=int, default=128)
    ap.add_argument("--eager", action="store_true")
    ap.add_argument("--repeat", type=int, default=200)
    args = ap.parse_args()
    import torch

    from av_agent_node.policy import PolicyConfig
    from av_agent_node.policy.attention import AttentionActorCritic
    from av_agent_node.policy.config import ObservationSpec
    from training import ppo
    from training.envs import EnvSpec

    torch.set_num_threads(1)
    env = EnvSpec("merge2", {})
    spec = ObservationSpec(env.feature_names())
    loss_fn = ppo.ppo_loss if args.eager else torch.compile(ppo.ppo_loss, dynamic=False)
    for n in (int(w) for w in args.widths.split(",")):
        net = AttentionActorCritic(PolicyConfig(arch="attention", num_rl=env.num_rl()), spec)
        opt = torch.optim.Adam(net.parameters(), lr=5e-4, eps=1e-5, fused=True)
        g = torch.Generator().manual_seed(0)
        b = args.steps
        mask = torch.arange(n)[None] < torch.randint(1, n + 1, (b,), generator=g)[:, None]
        pos = torch.rand(b, n, generator=g).double() * 500
        graph = net.graph(pos, mask, None)
        mb = {"obs": torch.randn(b, n, spec.dim, generator=g), "pos": pos, "mask": mask, "ctl": mask,
              "actions": torch.randn(b, n, generator=g), "edges": None, "pi_graph": graph, "vf_graph": graph}
        rest = [torch.randn(b, generator=g), torch.randn(b, n, generator=g), torch.randn(b, n, generator=g),
                torch.randn(b, generator=g), torch.randn(b, generator=g), torch.randn(b, generator=g)]

        def step():
            loss, _ = loss_fn(net, mb, *rest, torch.tensor(0.2), 0.3, 1.0, None, 0.0)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        for _ in range(20):  # compile and warm up
            step()
        t = time.perf_counter()
        for _ in range(args.repeat):
            step()
        print(f"width {n:>2}: {(time.perf_counter() - t) / args.repeat * 1e3:.2f} ms per minibatch step"
              f" ({'eager' if args.eager else 'compiled'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
