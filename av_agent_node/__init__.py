"""The per-vehicle AV controller node: a thin ROS adapter over ``fleet_control`` and ``fleet_policy``.

node (ControllerNode, one per slot: ``fleet_control.slot_controller`` on an rclpy node, its
subscriptions, load-policy service and command publisher; BridgeWatch; the process's spin loop),
listening (the process's listening node, switched on only while a slot is bound, and its
subscriptions; with --roadside, the roadside view's). `avfleet agent` runs it.
"""
