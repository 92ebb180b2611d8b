"""MergeSimulation: the one libsumo simulation of a process, stepped at the control rate.

This is the only place where actions are applied, observations are read and the reward is
computed; the trainer's rollout workers, the in-process evaluator, the PettingZoo wrapper and the
ROS bridge node all drive this object, so a policy sees the same numbers everywhere.

Flow's traps, and what this class does about them:

* Vehicles that leave during a sub-step (-1001 leaks). Arrivals are read after *every* SUMO
  sub-step; an AV that left is dropped from the AV set and from the pending actions at once, so
  no later sub-step commands it and no observation is built for it. Observations are only ever
  read, at the end of the step, from vehicles still in the network.
* State not cleared on reset. Every per-episode container lives in ``step_records.Episode``; ``reset``
  builds a new one, so nothing (AV sets, caches, counters) survives from the last episode.
* Vehicle ids repeat across resets ("rl_highway.0" exists in every episode). Nothing is keyed
  by id across episodes (see above), and StepResult.episode / MergeSimulation.episode count
  resets, so a consumer that keeps its own per-id state (the ROS bridge's slot pool) can tell
  the two apart.
* libsumo runs ONE simulation per process. A module-level owner guard refuses a second live
  MergeSimulation with a clear error; parallel rollouts use one subprocess per simulation.

Speed (the acceptance budget is 1.5x raw SUMO stepping): the per-step cost is four libsumo
getters per AV (lane, position, leader, follower; 0.2-0.8 us each through libsumo's SWIG core)
plus one getSpeed per vehicle, and plain-float arithmetic (numpy's per-call overhead is larger
than the work for tens of values); the set of vehicles is kept from the departed and arrived lists
instead of getIDList() each step, and the per-step objects are NamedTuples. Subscriptions were
measured and were slower for this few vehicles (avfleet bench --sections overhead; the figures in
CHANGELOG.md, "Older measurements").
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterable, Mapping
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from . import global_state as gstate
from . import network, outputs
from .config import ACCEL_BOUNDS, MIN_GAP, ScenarioConfig
from .libsumo_calls import fast_calls
from .metering import MeterBank
from .metrics import EpisodeMetrics
from .observation import AVObservation, compute_features, feature_row
from .reward import (
    desired_velocity,
    distance_term,
    free_flow_vehicles,
    headway_term,
    scheduled_vehicles,
    step_reward,
    system_speed_term,
    time_spent_term,
)
from .step_records import Episode, Moved, Snapshot, StepResult

if TYPE_CHECKING:
    from tqdm import tqdm

_owner: MergeSimulation | None = None  # the live simulation of this process, if any


def active_simulation() -> MergeSimulation | None:
    """The open MergeSimulation of this process, if any (libsumo allows one)."""
    return _owner if _owner is not None and not _owner.closed else None


class SimulationStateError(RuntimeError):
    """The simulation was used out of order (step before reset, step after done, two sims)."""


class MergeSimulation:
    """The merge scenario on libsumo. See the module docstring for the guarantees.

    ``sumo_output``: a folder under which every episode writes SUMO's summary, tripinfo and fcd
    outputs and its scenario.json, in ``episode_<index>_seed_<seed>/`` (outputs.EPISODE_DIR);
    ``reset(sumo_output=...)`` names one episode's folder instead.
    ``cache_dir``: where the generated files live (default $AVFLEET_CACHE_DIR or ~/.cache/avfleet).
    ``sumo_args``: extra SUMO options, e.g. more outputs. Options that make SUMO remove vehicles
    other than at the exit (teleporting, ``--collision.action remove``) are not supported: the
    vehicle set is kept from SUMO's departed/arrived lists.

    A config with sampled fields (``cfg.sampled_fields``, e.g. ``av_share="uniform:0.1:0.4"``) draws
    them at every ``reset(seed)`` from that seed alone (``cfg.for_episode(seed)``): the episode runs
    the cached network with a route file of its own, written into a private folder removed by
    ``close()``, and ``metrics()`` records the drawn values as ``scenario_draw``."""

    def __init__(self, cfg: ScenarioConfig, *, sumo_output: str | os.PathLike | None = None,
                 cache_dir: str | os.PathLike | None = None, sumo_args: tuple[str, ...] = ()):
        global _owner
        if _owner is not None and not _owner.closed:
            raise SimulationStateError(
                "libsumo runs one simulation per process and another MergeSimulation is open; "
                "close() it first, or run this one in a subprocess")
        self.cfg = cfg
        self.files = network.scenario_files(cfg, Path(cache_dir) if cache_dir else None)  # cfg.seed's draw
        self._draw_dir: Path | None = None  # the route files of sampled episodes
        self.net = network.network_info(str(self.files.net))
        self.network_length = self.net.feature_length  # L of the features (observation.py)
        self.sumo_output = Path(sumo_output) if sumo_output else None
        self.sumo_args = tuple(sumo_args)
        self.closed = False
        self._started = False
        self._episode_counter = -1
        self._ep: Episode | None = None
        self._exit_distance = dict(self.net.exit_distance)
        _owner = self
        import libsumo

        self._ls = libsumo
        self._V = libsumo.vehicle
        self._S = libsumo.simulation
        self._fast = fast_calls(libsumo)
        # lane id -> (edge id, lane index), so observations need no string parsing per step
        self._lane_split = {lane: (lane.rpartition('_')[0], int(lane.rpartition('_')[2]))
                            for lane in self.net.lane_length}

    # ------------------------------------------------------------------ lifecycle

    def sumo_command(self, seed: int, sumo_output: Path | None = None) -> list[str]:
        """The arguments SUMO is started with (after the binary name)."""
        # Every vehicle carries a tripinfo device, so that metrics() can read the time loss and
        # depart delay of the vehicles that have left, with or without tripinfo output. SUMO
        # formats those totals (and its output files) with --precision decimals: one fixed
        # value keeps the metrics the same whether or not outputs are written.
        args = ["-c", str(self.files.sumocfg), "--seed", str(seed),
                "--end", repr(self.cfg.episode_seconds), "--no-step-log", "true",
                "--no-warnings", "true", "--device.tripinfo.probability", "1", "--precision", "6"]
        if sumo_output is not None:
            args += ["--summary-output", str(sumo_output / "summary.xml"),
                     "--tripinfo-output", str(sumo_output / "tripinfo.xml"),
                     "--tripinfo-output.write-unfinished", "true",
                     "--tripinfo-output.write-undeparted", "true",
                     "--fcd-output", str(sumo_output / "fcd.xml"),
                     "--fcd-output.attributes", "id,type,speed,lane,pos"]
        return args + list(self.sumo_args)

    def reset(self, seed: int | None = None, *, sumo_output: str | os.PathLike | None = None) -> None:
        """Start a fresh episode. ``seed`` None uses cfg.seed. ``sumo_output`` (a folder) makes SUMO
        write summary.xml, tripinfo.xml and fcd.xml for this episode; they are complete once the
        next reset() or close() has run."""
        if self.closed:
            raise SimulationStateError("this MergeSimulation is closed")
        seed = self.cfg.seed if seed is None else int(seed)
        if not 0 <= seed <= 2**31 - 1:
            raise ValueError(f"seed must be in [0, 2^31 - 1], got {seed}")
        if sumo_output:
            out = Path(sumo_output)
        elif self.sumo_output:
            out = self.sumo_output / outputs.EPISODE_DIR.format(index=self._episode_counter + 1, seed=seed)
        else:
            out = None
        # A sampled field's value is drawn from the seed, into a route file of the episode's own.
        draw = self.cfg.draw(seed) if self.cfg.sampled_fields else None
        episode_cfg = self.cfg.replace(seed=seed, **(draw or {}))
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            (out / outputs.SCENARIO_FILE).write_text(json.dumps(episode_cfg.to_dict(), indent=2) + "\n")
        args = self.sumo_command(seed, out)
        routes = self._episode_routes(episode_cfg) if draw is not None else None
        if routes is not None:
            args += ["--route-files", str(routes)]
        if self._started:
            self._ls.load(args)
        else:
            if self._S.isLoaded():
                raise SimulationStateError("a libsumo simulation not owned by MergeSimulation is running")
            self._ls.start(["sumo"] + args)
            self._started = True
        self._episode_counter += 1
        self._ep = Episode(self._episode_counter, seed, MeterBank.of(self.cfg, self._ls))
        self._ep.snapshot = Snapshot([], {}, [])
        self._ep.draw = draw
        self._ep.reward_reference = self._reward_reference(episode_cfg)
        if routes is not None:  # the last episode's routes are no longer read
            for old in self._draw_dir.glob("*.rou.xml"):
                if old != routes:
                    old.unlink()

    def _reward_reference(self, episode_cfg: ScenarioConfig) -> float | None:
        """The count time-spent or distance divides by, from the episode's demand (reward.py)."""
        if episode_cfg.reward == "time-spent":
            inflow = episode_cfg.highway_inflow + episode_cfg.ramps * episode_cfg.ramp_inflow
            return scheduled_vehicles(episode_cfg.initial_vehicles, inflow, episode_cfg.episode_seconds)
        if episode_cfg.reward == "distance":
            exit_distance = self.net.exit_distance
            route_flows = [(episode_cfg.highway_inflow, self.net.highway_route_length)]
            route_flows += [(episode_cfg.ramp_inflow, exit_distance[chain[0]]) for chain in self.net.ramp_chains]
            return free_flow_vehicles(route_flows, episode_cfg.target_velocity)
        return None

    def _episode_routes(self, episode_cfg: ScenarioConfig) -> Path:
        """The route file of a sampled episode (its drawn inflows), in this simulation's own folder."""
        import tempfile

        if self._draw_dir is None:
            self._draw_dir = Path(tempfile.mkdtemp(prefix="avfleet-draws-"))
        path = self._draw_dir / f"episode_{self._episode_counter + 1}.rou.xml"
        path.write_text(network.routes_xml(episode_cfg, self.net))
        return path

    def close(self) -> None:
        """End the simulation (flushes SUMO's output files). Safe to call twice."""
        global _owner
        if self.closed:
            return
        if self._started:
            self._ls.close()
            self._started = False
        if self._draw_dir is not None:
            import shutil

            shutil.rmtree(self._draw_dir, ignore_errors=True)
            self._draw_dir = None
        self.closed = True
        if _owner is self:
            _owner = None

    def __enter__(self) -> MergeSimulation:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ state

    def _episode(self) -> Episode:
        if self._ep is None:
            raise SimulationStateError("call reset() before using the simulation")
        return self._ep

    @property
    def episode(self) -> int:
        return self._episode().index

    @property
    def seed(self) -> int:
        return self._episode().seed

    @property
    def scenario_draw(self) -> dict | None:
        """The sampled fields' values of this episode (None when the scenario samples nothing)."""
        draw = self._episode().draw
        return None if draw is None else dict(draw)

    @property
    def step_index(self) -> int:
        return self._episode().step_index

    @property
    def time(self) -> float:
        return self._episode().time

    @property
    def done(self) -> bool:
        return self._episode().done

    @property
    def av_ids(self) -> list[str]:
        """AVs in the network now, closest to the exit first (ties broken by id)."""
        return list(self._episode().av_ids)

    @property
    def vehicle_ids(self) -> list[str]:
        """Every vehicle in the network now, in departure order."""
        return list(self._episode().present)

    # ------------------------------------------------------------------ stepping

    def step(self, actions: Mapping[str, float] | None = None) -> StepResult:
        """Advance one control step (cfg.sims_per_step SUMO steps).

        ``actions`` maps AV ids to accelerations (m/s^2), clipped to ACCEL_BOUNDS and applied at
        every sub-step as slowDown(id, max(v + a*dt, 0), 1e-3), as Flow does. AVs without an
        action are driven by SUMO's IDM; ids that are not AVs on the road are ignored and listed
        in StepResult.ignored_actions. A non-finite action is a bug upstream and raises."""
        ep = self._episode()
        if ep.done:
            raise SimulationStateError("the episode is over; call reset()")
        cfg = self.cfg
        pending, ignored = self._pending_actions(ep, actions)
        idm_avs = tuple(v for v in ep.av_ids if v not in pending)
        controlled = tuple(pending)
        moved = self._advance(ep, pending)
        ep.step_index += 1
        ep.time = self._fast.time()
        collided = moved.collisions > 0

        snap = self._read_snapshot(ep.present, ep.avs)
        ep.snapshot = snap
        ep.av_ids = av_ids = [r[1] for r in snap.rows]
        ep.observations = None
        speeds = snap.speeds
        speed_sum = sum(speeds)
        waiting = len(self._fast.pending())
        if cfg.reward == "flow":
            c1 = desired_velocity(speeds, cfg.target_velocity)
        elif cfg.reward == "demand":
            c1 = system_speed_term(speed_sum, len(speeds) + waiting, cfg.target_velocity)
        elif cfg.reward == "time-spent":
            c1 = time_spent_term(len(speeds) + waiting, ep.reward_reference)
        else:
            c1 = distance_term(speed_sum, moved.served_speed, ep.reward_reference, cfg.target_velocity)
        reward = step_reward(c1, snap.c2, collided)

        ep.terminated = collided
        ep.truncated = ep.step_index >= cfg.horizon and not collided
        ep.done = done = collided or ep.truncated
        ep.metrics.record_step(speed_sum, len(speeds), waiting, len(av_ids), len(controlled), len(idm_avs), reward)
        return StepResult(ep.step_index, ep.time, ep.index, reward, c1, snap.c2, collided, collided,
                          ep.truncated, done, len(speeds), waiting, len(av_ids), controlled, idm_avs,
                          tuple(ignored), moved.departed_avs, moved.arrived_avs, moved.arrivals, moved.collisions)

    @staticmethod
    def _pending_actions(ep: Episode, actions: Mapping[str, float] | None) -> tuple[dict[str, float], list[str]]:
        """The actions for AVs on the road, clipped to ACCEL_BOUNDS, and the ids that are not."""
        pending: dict[str, float] = {}
        ignored: list[str] = []
        if actions:
            lo, hi = ACCEL_BOUNDS
            avs = ep.avs
            for vid, a in actions.items():
                if vid not in avs:
                    ignored.append(vid)
                    continue
                a = float(a)
                if not math.isfinite(a):
                    raise ValueError(f"non-finite action {a!r} for {vid}")
                pending[vid] = lo if a < lo else hi if a > hi else a
        return pending, ignored

    def _advance(self, ep: Episode, pending: dict[str, float]) -> Moved:
        """The SUMO sub-steps of one control step: apply the actions at each, then track who
        entered (setting their speed and lane-change modes) and who left; stop on a collision."""
        f = self._fast
        cfg = self.cfg
        avs, present, m, meters = ep.avs, ep.present, ep.metrics, ep.meters
        dt = cfg.sim_step
        speed_mode = cfg.speed_mode
        lc_mode = network.LANE_CHANGE_MODE
        get_speed, slow_down = f.speed, f.slow_down
        departed_avs: list[str] = []
        arrived_avs: list[str] = []
        arrivals = 0
        collisions = 0
        served_speed = 0.0
        # The speeds read at the end of the last step are the speeds now: the first sub-step
        # needs no getSpeed calls, and a vehicle that leaves is credited with its last one.
        last_speed = ep.snapshot.speed_of
        for sub in range(cfg.sims_per_step):
            for vid, a in pending.items():
                v = (last_speed[vid] if sub == 0 else get_speed(vid)) + a * dt
                slow_down(vid, v if v > 0.0 else 0.0, 1e-3)
            f.step()
            departed = f.departed()
            if departed:
                m.departures += len(departed)
                present.update(dict.fromkeys(departed))
                for vid in departed:
                    # Flow sets the speed mode of every vehicle as it departs (docs/scenario.md).
                    f.set_speed_mode(vid, speed_mode if meters is None else meters.speed_mode(vid, speed_mode))
                    f.set_lc_mode(vid, lc_mode)
                    if f.type_id(vid) == network.AV_TYPE:
                        avs.add(vid)
                        departed_avs.append(vid)
                        m.av_departures += 1
            arrived = f.arrived()
            if arrived:
                arrivals += len(arrived)
                for vid in arrived:
                    present.pop(vid, None)
                    served_speed += last_speed.get(vid, 0.0)  # 0: it entered and left within the step
                    if vid in avs:
                        avs.discard(vid)
                        pending.pop(vid, None)  # never command a vehicle that has left
                        arrived_avs.append(vid)
            if meters is not None:
                meters.after_step(f.time())
            if f.colliding():
                collisions += len(f.collisions()) or 1
                break  # Flow stops sub-stepping on a crash
        m.arrivals += arrivals
        m.collisions += collisions
        return Moved(tuple(departed_avs), tuple(arrived_avs), arrivals, collisions, served_speed)

    def _read_snapshot(self, present: dict[str, None], avs: set[str]) -> Snapshot:
        """Read everything the reward and the observations need, once, at the end of a step."""
        f = self._fast
        get_lane, get_pos, get_leader, get_follower = f.lane, f.pos, f.leader, f.follower
        L = self.network_length
        speeds = list(map(f.speed, present))
        speed_of = dict(zip(present, speeds))  # leader/follower/AV speeds without more calls
        exit_distance = self._exit_distance
        rows = []
        c2 = 0.0
        for vid in avs:
            lane = get_lane(vid)
            v = speed_of[vid]
            # Raw getLeader: ("", -1) or (id, gap from our front bumper + minGap to its back).
            lead_id, gap = get_leader(vid, L)
            if lead_id:
                lead_gap, lead_speed = gap + MIN_GAP, speed_of[lead_id]
            else:
                lead_id = lead_gap = lead_speed = None
            # getFollower: ("", -1) or (id, gap from its front bumper + minGap to our back).
            follow_id, gap = get_follower(vid, L)
            if follow_id:
                follow_gap, follow_speed = gap + MIN_GAP, speed_of[follow_id]
            else:
                follow_id = follow_gap = follow_speed = None
            c2 += headway_term(v, lead_gap)
            rows.append((exit_distance[lane] - get_pos(vid), vid, lane, v, lead_id, lead_gap,
                         lead_speed, follow_id, follow_gap, follow_speed,
                         feature_row(v, lead_speed, lead_gap, follow_speed, follow_gap, L)))
        # Closest to the exit first; ties by id, so the order does not depend on set order.
        rows.sort()  # by position; ties by id (ids are unique, so later fields never compare)
        return Snapshot(speeds, speed_of, rows, c2)

    # ------------------------------------------------------------------ observations

    def features(self) -> np.ndarray:
        """(N, 5) float32 features of the AVs in av_ids order (the policy's input)."""
        snap = self._episode().snapshot
        if snap.features is None:
            snap.features = compute_features([r[10] for r in snap.rows])
        return snap.features

    def observations(self) -> dict[str, AVObservation]:
        """AV id -> AVObservation at the end of the last step, in av_ids order. Computed once per
        step; only vehicles in the network now appear (an AV that left mid-step is in
        StepResult.arrived_avs instead)."""
        ep = self._episode()
        if ep.observations is None:
            feats = self.features()
            lane_split = self._lane_split
            obs = {}
            for i, (position, vid, lane_id, v, lead_id, lead_gap, _, follow_id, follow_gap, _,
                    _) in enumerate(ep.snapshot.rows):
                edge, index = lane_split[lane_id]
                obs[vid] = AVObservation(vid, feats[i], position, v, edge, index, lane_id,
                                         lead_id, lead_gap, follow_id, follow_gap)
            ep.observations = obs
        return ep.observations

    def lane_vehicles(self, lanes: Iterable[str]) -> list[tuple[str, str, float, float]]:
        """(vehicle id, lane id, metres from the lane's start, speed) of every vehicle on ``lanes``
        at the end of the last step: what a roadside unit reads (merge_scenario.roadside)."""
        self._episode()
        on_lane, f = self._ls.lane.getLastStepVehicleIDs, self._fast
        return [(vid, lane, f.pos(vid), f.speed(vid)) for lane in lanes for vid in on_lane(lane)]

    def global_state(self) -> gstate.GlobalState:
        """The global state at the end of the last step (merge_scenario.global_state): every
        vehicle in the network and the queue at every entrance. A centralised critic's input,
        read from libsumo once per step and only when asked for, so a run that never asks (the
        evaluator, the ROS bridge) pays nothing."""
        ep = self._episode()
        if ep.snapshot.global_state is None:
            ep.snapshot.global_state = self._read_global_state(ep.present, ep.snapshot)
        return ep.snapshot.global_state

    def _read_global_state(self, present: dict[str, None], snap: Snapshot) -> gstate.GlobalState:
        """The vehicles' lanes and positions (the AVs' from the snapshot), the speeds the snapshot
        read, and the pending vehicles by the entrance of their route."""
        f = self._fast
        exit_distance, classes, entrance = self._exit_distance, self._lane_classes, self._entrances
        av_rows = {r[1]: r for r in snap.rows}
        distance, lane_class, av = [], [], []
        for vid in present:
            row = av_rows.get(vid)
            if row is None:
                lane = f.lane(vid)
                distance.append(exit_distance[lane] - f.pos(vid))
            else:
                lane = row[2]
                distance.append(row[0])
            lane_class.append(classes[lane])
            av.append(row is not None)
        queues = [0] * (1 + self.net.ramps)
        for vid in f.pending():
            queues[entrance[f.route(vid)]] += 1
        return gstate.encode(distance, lane_class, snap.speeds, av, queues, self._road_length)

    @cached_property
    def _lane_classes(self) -> dict[str, int]:
        return gstate.lane_classes(self.net)

    @cached_property
    def _entrances(self) -> dict[str, int]:
        return gstate.entrances(self.net)

    @cached_property
    def _road_length(self) -> float:
        """The longest route's length: the global state's positions are divided by it."""
        return max(self._exit_distance.values())

    # ------------------------------------------------------------------ metrics

    def metrics(self) -> EpisodeMetrics:
        """Metrics of the current episode so far (final once done)."""
        ep = self._episode()
        return ep.metrics.finish(self.cfg.name, ep.seed, self.cfg.control_dt, self._total_delay(),
                                 ep.terminated, ep.truncated, ep.draw)

    def _total_delay(self) -> float:
        """SUMO's timeLoss + departDelay summed over every scheduled vehicle: those that left
        (the tripinfo devices' totals), those in the network and those still waiting to enter
        (whose depart delay is the time they have waited so far), as tripinfo output would
        write them with unfinished and undeparted trips."""
        S, V = self._S, self._V
        arrived = int(S.getParameter("", "device.tripinfo.count"))
        total = 0.0
        if arrived:
            total += arrived * float(S.getParameter("", "device.tripinfo.timeLoss"))
            total += float(S.getParameter("", "device.tripinfo.totalDepartDelay"))
        for vid in self._episode().present:
            total += V.getTimeLoss(vid) + V.getDepartDelay(vid)
        for vid in S.getPendingVehicles():
            total += V.getDepartDelay(vid)
        return total

    def run_episode(self, policy: Callable[[MergeSimulation], Mapping[str, float] | None] | None = None,
                    seed: int | None = None, *, sumo_output: str | os.PathLike | None = None,
                    progress: tqdm | None = None) -> EpisodeMetrics:
        """Reset and run to the end. ``policy(sim) -> actions dict`` (None: IDM for every AV)."""
        self.reset(seed, sumo_output=sumo_output)
        while not self._episode().done:
            self.step(policy(self) if policy is not None else None)
            if progress is not None:
                progress.update(1)
        return self.metrics()


def run_idm(cfg: ScenarioConfig, seeds: Iterable[int], *, sumo_output: str | os.PathLike | None = None,
            progress: tqdm | None = None) -> list[dict]:
    """The IDM baseline (every AV driven by SUMO's car-following model): one episode per seed,
    each episode's metrics as a dict with its ``wall_s``. Opens and closes this process's one
    simulation."""
    import time

    episodes = []
    with MergeSimulation(cfg, sumo_output=sumo_output) as sim:
        for seed in seeds:
            t = time.perf_counter()
            m = sim.run_episode(None, seed, progress=progress)
            episodes.append(m.to_dict() | {"wall_s": time.perf_counter() - t})
            if progress is not None:
                progress.update(cfg.horizon - m.steps)  # an episode cut short by a collision
    return episodes
