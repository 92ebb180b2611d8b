"""Decentralised control without ROS: what each vehicle's controller does, and the fleet around it.

comms (receiver-side loss models), controller (one vehicle's decision from what it hears),
slots (binding AVs to controller slots), policy_loading (the checks before a policy may drive),
decentralised (a whole fleet episode in one process, as the ROS fleet runs it); what a slot's
controller node does with its messages: slot_controller (one slot), step_gather (a step's messages
and when it is answered), shared_hearing (what a process hears for all its slots), policy_swap
(live swaps and the fleet's state), refusals (which messages are not the bridge's, counted),
bridge_presence (when the bridge is gone), message_bounds (a scenario's size bounds). The ROS nodes
(sumo_bridge_node, av_agent_node) are thin adapters over these.
"""
