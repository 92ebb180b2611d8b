"""The shared AV policy, pure torch (no ROS): attention network, MLP baseline, checkpoint format.

    from fleet_policy import Policy, PolicyConfig, load_checkpoint

    policy = load_checkpoint("checkpoints/merge2_attention", expected_spec=FEATURE_NAMES)
    accel = policy.act_one(own_features, own_position, neighbour_features, neighbour_positions)
    policy.policy_hash   # 16 hex digits, goes into every AccelCmd

See docs/policy.md.
"""

from .base import ActorCritic, PolicyOutput
from .checkpoint import CheckpointError, load_checkpoint, read_metadata, save_checkpoint
from .config import ActionSpec, ConfigError, ObservationSpec, PolicyConfig
from .edge_classes import edge_classes
from .nets import build_net
from .policy import Actions, Policy

__all__ = [
    "ActionSpec", "Actions", "ActorCritic", "CheckpointError", "ConfigError", "ObservationSpec", "Policy",
    "PolicyConfig", "PolicyOutput", "build_net", "edge_classes", "load_checkpoint", "read_metadata",
    "save_checkpoint",
]
