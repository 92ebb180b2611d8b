"""Offline PPO training of the shared AV policy (no ROS). See docs/training.md."""
