#!/usr/bin/env python
"""One PPO minibatch step (forward, backward, Adam) of the merge2 attention network, timed.

Developer tool: it times one trainer kernel in isolation, for work on the trainer; `avfleet bench --sections train` gives the product's training speed.

    .venv/bin/python scripts/bench_ppo_step.py [--widths 4,8,12] [--steps 128] [--eager]

Random observations, 128 steps per minibatch (Flow's setting), padded to each agent width in
turn, one torch thread per process, compiled losses as the trainer runs them (``--eager``:
without torch.compile). For each width it prints milliseconds per minibatch step for the
policy's half alone, the value's half alone, and both halves at once in two processes, which is
how the trainer updates (training/value_update.py); docs/training.md quotes it.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time


def _stepper(width: int, half: str, steps: int, eager: bool):
    """A function doing one minibatch step of ``half`` ("policy" or "value")."""
    import torch

    from fleet_policy import PolicyConfig
    from fleet_policy.attention import AttentionActorCritic
    from fleet_policy.config import ObservationSpec
    from training import objective, value_update
    from training.envs import EnvSpec

    torch.set_num_threads(1)
    env = EnvSpec("merge2", {})
    spec = ObservationSpec(env.feature_names())
    net = AttentionActorCritic(PolicyConfig(arch="attention", num_rl=env.num_rl()), spec)
    g = torch.Generator().manual_seed(0)
    n, b = width, steps
    mask = torch.arange(n)[None] < torch.randint(1, n + 1, (b,), generator=g)[:, None]
    pos = torch.rand(b, n, generator=g).double() * 500
    graph = net.graph(pos, mask, None)
    mb = {"obs": torch.randn(b, n, spec.dim, generator=g), "pos": pos, "mask": mask, "ctl": mask,
          "actions": torch.randn(b, n, generator=g), "edges": None, "pi_graph": graph, "vf_graph": graph}
    vec = lambda: torch.randn(b, generator=g)  # noqa: E731
    if half == "policy":
        fn = objective.policy_loss
        args = (net, mb, vec(), torch.randn(b, n, generator=g), torch.randn(b, n, generator=g), vec(),
                torch.tensor(0.2), 0.3, 0.0)
        params = [p for k, p in net.named_parameters() if not k.startswith(value_update.VALUE_PREFIX)]
    else:
        fn = value_update.critic_loss
        args = (net, mb, vec(), vec(), None)
        params = [p for _, p in value_update.value_parameters(net)]
    fn = fn if eager else torch.compile(fn, dynamic=False)
    opt = torch.optim.Adam(params, lr=5e-4, eps=1e-5, fused=True)

    def step():
        out = fn(*args)
        loss = out[0] if isinstance(out, tuple) else out
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(20):  # compile and warm up
        step()
    return step


def _timed(width, half, steps, eager, repeat, barrier, results) -> None:
    step = _stepper(width, half, steps, eager)
    barrier.wait()  # both processes start timing together
    t = time.perf_counter()
    for _ in range(repeat):
        step()
    results.put((half, (time.perf_counter() - t) / repeat * 1e3))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--widths", default="4,8,12")
    ap.add_argument("--steps", type=int, default=128)
    ap.add_argument("--eager", action="store_true")
    ap.add_argument("--repeat", type=int, default=200)
    args = ap.parse_args()
    ctx = mp.get_context("spawn")
    mode = "eager" if args.eager else "compiled"
    for width in (int(w) for w in args.widths.split(",")):
        row = {}
        for halves in (["policy"], ["value"], ["policy", "value"]):
            barrier, results = ctx.Barrier(len(halves)), ctx.Queue()
            procs = [ctx.Process(target=_timed, args=(width, h, args.steps, args.eager, args.repeat, barrier, results))
                     for h in halves]
            for p in procs:
                p.start()
            ms = dict(results.get() for _ in procs)
            for p in procs:
                p.join()
            row[" + ".join(halves)] = max(ms.values())
        print(f"width {width:>2} ({mode}, ms per minibatch step): policy half {row['policy']:.2f}, "
              f"value half {row['value']:.2f}, both at once in two processes {row['policy + value']:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
