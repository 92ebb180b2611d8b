"""The per-vehicle AV controller node: a thin ROS adapter over ``fleet_control`` and ``fleet_policy``.

node (one ControllerNode per slot: hears its neighbours' observations, decides, publishes its
command, swaps policies live). `avfleet agent` runs it.
"""
