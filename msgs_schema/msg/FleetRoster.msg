# Which AV is bound to which controller slot at one control step, published on /fleet/roster.

# stamp: simulation time at the start of that step (the fleet's clock); frame_id: "map".
std_msgs/Header header

# Episode index within the run (0-based); steps restart at 0 each episode.
uint32 episode
# Control step the roster belongs to.
uint64 step
# Bound slots; a slot absent from the list is free.
RosterEntry[] entries
# AVs on the road that found no free slot and are driven by SUMO's IDM.
string[] unbound_vehicle_ids
# HMAC-SHA256 of every other field, under the sender's key (fleet_contract/auth.py, docs/SECURITY.md);
# empty: unauthenticated, refused.
uint8[] mac
