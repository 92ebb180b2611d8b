"""How the policy normalises the gap features (``--feature-scale``). No torch import here (PPOConfig
reads FEATURE_SCALES).

The features on the wire are the scenario's (merge_scenario/observation.py) and stay so: a gap is
divided by the network length L, about 948 m on merge0/1/2, so the gaps that decide a merge, tens of
metres (the median in training reads 0.015), reach the network at a hundredth of the range of the
speed features. ``unit`` rescales them inside the policy instead, in its ObservationSpec (applied
by the network, stored in the checkpoint, so every consumer of the checkpoint reads the same
numbers): the network reads gap / 100 m, a fixed length in metres whatever L is, so a 10 m headway
reads 0.1 and a 100 m one 1.0, about the range of the speeds; a missing leader or follower (gap L)
reads L / 100 m, 9.5 on merge2.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .envs import EnvSpec

FEATURE_SCALES = ("network", "unit")
GAP_FEATURES = ("lead_gap", "follow_gap")  # the features that are a gap / L
UNIT_GAP_M = 100.0  # what a gap is divided by under 'unit'


def feature_scales(feature_names: Sequence[str], feature_scale: str, env_spec: EnvSpec) -> tuple[float, ...]:
    """The ObservationSpec scales of ``feature_names``: 1 for each under ``network`` (the features as
    they come), and ``UNIT_GAP_M / L`` for the gaps under ``unit``, so that (gap / L) / scale is
    gap / UNIT_GAP_M."""
    if feature_scale == "network":
        return (1.0,) * len(feature_names)
    gap_scale = UNIT_GAP_M / env_spec.feature_length()
    return tuple(gap_scale if name in GAP_FEATURES else 1.0 for name in feature_names)
