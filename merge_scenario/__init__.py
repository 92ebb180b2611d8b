"""The merge benchmark (Flow's merge0/merge1/merge2) on SUMO through libsumo. No ROS here.

    from merge_scenario import get_scenario, MergeSimulation
    cfg = get_scenario("merge2", horizon=100, seed=3)
    sim = MergeSimulation(cfg)
    sim.reset()
    while not sim.done:
        obs = sim.observations()          # AV id -> AVObservation
        res = sim.step({vid: 0.0 for vid in obs})
    print(sim.metrics().to_dict())
    sim.close()

Modules: config (parameters, validation), sampling (fields drawn per episode from its seed),
network (net/route files, cache, what SUMO built), observation (features), reward, metrics,
simulation (the libsumo loop), export (a plain SUMO config for sumo/sumo-gui), plot (time-space
diagram), pettingzoo_env (ParallelEnv wrapper), global_state (a step's whole road and queues, what a
centralised critic sees in training), roadside (the ramps' vehicles a roadside unit at each
merge sees).
"""

from .config import ACCEL_BOUNDS, SCENARIOS, ScenarioConfig, ScenarioError, get_scenario
from .metrics import EpisodeMetrics
from .network import NetworkInfo, scenario_files
from .observation import FEATURE_NAMES, AVObservation
from .simulation import MergeSimulation, SimulationStateError, StepResult, run_idm

__all__ = [
    "ACCEL_BOUNDS", "FEATURE_NAMES", "SCENARIOS", "AVObservation", "EpisodeMetrics",
    "MergeSimulation", "NetworkInfo", "ScenarioConfig", "ScenarioError", "SimulationStateError",
    "StepResult", "get_scenario", "run_idm", "scenario_files",
]
