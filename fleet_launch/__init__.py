"""A fleet as a Python object: the bridge and one controller node per slot, each its own OS process,
supervised (a dead controller is restarted), stopped by PID; the options of the fleet's processes
and the errors they raise. No command line here beyond the options' schema; `avfleet run` is
`Fleet` with a progress bar.

    from fleet_launch import Fleet
    with Fleet(scenario="merge2", pool=8, horizon=200, loss=0.2, out="runs/x") as fleet:
        fleet.wait_ready()
        results = fleet.results()

Modules: fleet (Fleet), children (supervision), processes (start and stop by PID, the fork
server), reaper (cleans up after a killed launcher), process_options and fleet_options (the
options of the launcher, the bridge and the controllers), drivers (policy or rule-based
controller), commandline (CommandError, ``--set``, options from a config dataclass).
"""

from .fleet import Fleet, FleetError

__all__ = ["Fleet", "FleetError"]
