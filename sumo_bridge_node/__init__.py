"""The SUMO bridge node: a thin ROS adapter over ``merge_scenario`` (the pure simulation core).

node (the Bridge: publishes observations, roster and /clock, applies the commands it accepts),
inbox (the per-step command inbox and its rejection reasons). `avfleet bridge` runs it.
"""
