"""`avfleet bench`'s measurements: every speed figure of the product against its baseline, measured in
the same run, and the report (docs/BENCHMARKS.md) that holds them.

Modules: sections (simulation, evaluation, training, fleet, scaling), results (targets, headline,
comparison with an earlier run, the Markdown), libsumo_episodes (raw libsumo stepping), load_watch
(other processes' load during a section), ray_rollouts (rollouts on a Ray cluster), training_copy
(PPO iterations of a copy of a training run).
"""
