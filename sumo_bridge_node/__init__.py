"""The SUMO side of avfleet.

``sumo_bridge_node.scenario`` is the pure-libsumo merge benchmark (network, traffic, observations,
reward, metrics) that the trainer, the evaluator and the ROS bridge node all share. Nothing in
this package imports ROS; the bridge node that does lives beside it and imports the scenario.
"""
