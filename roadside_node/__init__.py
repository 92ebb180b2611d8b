"""The roadside node: a thin ROS adapter over ``merge_scenario.roadside``.

node (RoadsideNode: the roadside unit at the merges on an rclpy node of its own, in the bridge's
process, publishing each step's signed view on ``roadside/view``). `avfleet bridge --roadside` runs it.
"""
