"""Decentralised control without ROS: what each vehicle's controller does, and the fleet around it.

comms (receiver-side loss models), controller (one vehicle's decision from what it hears),
slots (binding AVs to controller slots), policy_loading (the checks before a policy may drive),
decentralised (a whole fleet episode in one process, as the ROS fleet runs it). The ROS nodes
(sumo_bridge_node, av_agent_node) are thin adapters over these.
"""
