"""av_agent_node: the per-vehicle AV controller.

``av_agent_node.policy`` is pure torch (no ROS): the shared attention policy, the centralised MLP
baseline and the checkpoint format. The ROS node that runs one controller per vehicle builds on it.
"""
