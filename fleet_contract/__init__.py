"""The bottom layer: the fleet's contract and infrastructure, shared by every other package.

topics (topic and service names, QoS), rosenv (the loopback-only ROS environment and its Fast DDS
profile), report (result tables, confidence intervals, JSON). Nothing here imports another
avfleet package.
"""
