"""The shared per-step rewards. Four, chosen by ``ScenarioConfig.reward``; all are

    r = max(c1 + 0.1 * c2, 0), and 0 on a collision
    c2 = sum over AVs with a leader and v > 0 of min(max(gap / v, 0) - 1, 0)

and they differ in the first term c1 (N vehicles in the network, W waiting to enter, t the
target speed, 20 m/s):

``flow`` (Flow's WaveAttenuationMergePOEnv.compute_reward, the paper's):
    c1 = max(||t·1|| - ||v - t||, 0) / ||t·1||     over every vehicle in the network
``demand`` (the whole traffic demand):
    c1 = sum_i v_i / (t * (N + W))
``time-spent`` (the total time the demand spends, penalised):
    c1 = max(1 - (N + W) / M, 0)      M = initial vehicles + inflow (veh/h) * episode seconds / 3600
``distance`` (the distance the network carries the demand):
    c1 = (sum_i v_i + sum_j u_j) / (t * F)   F = sum over routes of inflow (veh/s) * length / t,
                                             u_j: each vehicle that left during the step at its
                                             speed at the end of the step before

Flow's c1 looks only at the vehicles in the network, so AVs that crawl near the entrance and keep
SUMO from inserting the next vehicles raise it: fewer, faster vehicles inside. ``demand``'s c1 is
the system mean speed of the step over the target, every vehicle waiting to enter counting at
0 m/s: a queue held at the entrance costs reward, and so does a vehicle that leaves late. Being a
mean, it ignores how many vehicles are served (40 or 20 at 10 m/s score the same), and a fast
vehicle leaving lowers it.

``time-spent`` and ``distance`` count the vehicles served. They are built so that PPO can use
them as it uses the others:

* Never below 0, so a collision (0, and the end of the episode) is the worst a step can do. The
  plain penalty -(N + W) is negative at every step, so ending the episode early would pay: a crash
  stops the penalty, and PPO would learn to crash. ``time-spent`` therefore pays 1 - (N + W) / M:
  M, the vehicles the scenario's demand schedules over the whole episode, bounds N + W (SUMO keeps
  every vehicle it could not insert waiting: no --max-depart-delay), so c1 is in [0, 1] and every
  step driven on earns at least the crash's 0. As N + W = scheduled(t) - served(t) and the
  schedule does not depend on the policy, the return ranks policies by the total time spent,
  sum_t (N + W) dt, which is the same as by how early they serve the demand.
* On today's scale: c1 is about 1 at its best, like ``demand``'s at the target speed, so the
  headway term's weight 0.1 means what it means there. Both divisors are fixed counts taken from
  the episode's demand (its drawn inflows where a scenario samples them), never the step's own N:
  dividing by N is what makes ``demand`` blind to how many vehicles are served. F is the number of
  vehicles the demand keeps in the network when it drives its routes at the target speed; in
  steady traffic sum_i v_i is the served flow times the route length whatever the speed, so
  ``distance``'s c1 is about the share of the demand served, and 40 vehicles at 10 m/s earn twice
  what 20 do.
* A served vehicle does not lower ``distance``: in the step it leaves it counts at its last speed,
  as if it had driven on, so over an episode each vehicle is credited with its whole route (to
  within one step's drive), and ``distance``'s return is the vehicle distance travelled. After it
  has left it has no route left to drive, and its room lets the next vehicle in.

The inner max(gap / v, 0) is Flow's: a negative gap (two vehicles overlapping on the merge's
internal lanes) costs at most -1 per AV, as it did in Flow. The terms are pure functions of
plain numbers so a test can recompute them by hand from a recorded step (plain Python, not numpy:
a step has tens of vehicles, where numpy's per-call overhead dominates).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

REWARDS = ("flow", "demand", "time-spent", "distance")
# The rewards measured against the episode's demand (scheduled_vehicles, free_flow_vehicles).
SERVED_REWARDS = ("time-spent", "distance")
ETA1 = 1.0
ETA2 = 0.1
T_MIN = 1.0  # smallest acceptable time headway (s)


def desired_velocity(speeds: Sequence[float], target: float) -> float:
    """c1 in [0, 1]: 1 when every vehicle drives at the target speed; 0 with no vehicles."""
    n = len(speeds)
    if n == 0:
        return 0.0
    max_cost = target * math.sqrt(n)
    cost = math.dist(speeds, [target] * n)  # ||v - t|| in C
    return max(max_cost - cost, 0.0) / max_cost


def system_speed_term(speed_sum: float, in_system: int, target: float) -> float:
    """``demand``'s c1 >= 0: sum of speeds over (vehicles in the network + waiting) / target."""
    return speed_sum / (target * in_system) if in_system else 0.0


def scheduled_vehicles(initial: int, inflow_vph: float, seconds: float) -> float:
    """``time-spent``'s M: the vehicles an episode of ``seconds`` schedules (the initial ones and
    every inflow's), an upper bound on those in the system at any step."""
    return initial + inflow_vph * seconds / 3600.0


def free_flow_vehicles(route_flows: Iterable[tuple[float, float]], target: float) -> float:
    """``distance``'s F: the vehicles in the network when each route's inflow (veh/h) drives its
    length (m) at the target speed (m/s)."""
    return sum(vph / 3600.0 * length for vph, length in route_flows) / target


def time_spent_term(in_system: int, scheduled: float) -> float:
    """``time-spent``'s c1 in [0, 1]: the share of the episode's demand not in the system now."""
    return max(1.0 - in_system / scheduled, 0.0)


def distance_term(speed_sum: float, served_speed_sum: float, free_flow: float, target: float) -> float:
    """``distance``'s c1 >= 0: the distance the network carried in the step, the vehicles that left
    during it at their last speed, over the target speed times F."""
    return (speed_sum + served_speed_sum) / (target * free_flow)


def headway_term(speed: float, lead_gap: float | None, t_min: float = T_MIN) -> float:
    """One AV's contribution to c2 (<= 0); 0 without a leader (lead_gap None) or at standstill."""
    if lead_gap is None or speed <= 0:
        return 0.0
    headway = lead_gap / speed
    if headway < 0.0:
        headway = 0.0
    return headway - t_min if headway < t_min else 0.0


def headway_penalty(av_speeds: Sequence[float], lead_gaps: Sequence[float | None],
                    t_min: float = T_MIN) -> float:
    """c2 <= 0: penalises AV time headways below t_min (lead_gaps[i] None: no leader)."""
    return sum(headway_term(v, g, t_min) for v, g in zip(av_speeds, lead_gaps))


def step_reward(c1: float, c2: float, collided: bool) -> float:
    """The step's reward, >= 0 for every reward: a collision's 0 is the worst a step can earn."""
    if collided:
        return 0.0
    return max(ETA1 * c1 + ETA2 * c2, 0.0)
