"""Studies: trainings, held-out evaluations and loss sweeps from one spec file, and the figures and
tables regenerated from their logs; the statistics of `avfleet compare`. `avfleet study` and
`avfleet compare` are thin commands over this package.

Modules: spec (the spec file, parsed and checked), folder (the study and run folders), plan (the
tasks and the loop that runs them), executors (local processes or Ray tasks), render (figures,
tables, the summary), loss_figure (the loss sweep's figure and table), comparison (the tables and
tests of `avfleet compare`).
"""
