"""The shared per-step rewards. Two, chosen by ``ScenarioConfig.reward``; both are

    r = max(c1 + 0.1 * c2, 0), and 0 on a collision
    c2 = sum over AVs with a leader and v > 0 of min(max(gap / v, 0) - 1, 0)

and they differ in the speed term c1:

``flow`` (Flow's WaveAttenuationMergePOEnv.compute_reward, the paper's):
    c1 = max(||t·1|| - ||v - t||, 0) / ||t·1||     over every vehicle in the network, t = 20 m/s
``demand`` (the whole traffic demand):
    c1 = sum_i v_i / (t * (N + W))                 N vehicles in the network, W waiting to enter

Flow's c1 looks only at the vehicles in the network, so AVs that crawl near the entrance and keep
SUMO from inserting the next vehicles raise it: fewer, faster vehicles inside. ``demand``'s c1 is
the system mean speed of the step over the target, every vehicle waiting to enter counting at
0 m/s: a queue held at the entrance costs reward, and so does a vehicle that leaves late.

The inner max(gap / v, 0) is Flow's: a negative gap (two vehicles overlapping on the merge's
internal lanes) costs at most -1 per AV, as it did in Flow. The terms are pure functions of
plain numbers so a test can recompute them by hand from a recorded step (plain Python, not numpy:
a step has tens of vehicles, where numpy's per-call overhead dominates).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

REWARDS = ("flow", "demand")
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
    if collided:
        return 0.0
    return max(ETA1 * c1 + ETA2 * c2, 0.0)
