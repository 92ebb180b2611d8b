# What the roadside unit at the merges sees at one control step, published on roadside/view.

# stamp: simulation time at the start of that step (the fleet's clock); frame_id: "map".
std_msgs/Header header

# Episode index within the run (0-based); steps restart at 0 each episode.
uint32 episode
# Control step the view belongs to (the step of that step's roster and observations).
uint64 step
# The unit's range (m): it sees the ramp vehicles at most this far from their merge point.
float64 range_m
# The vehicles on every ramp within range, merge by merge, closest to the merge point first.
RampVehicle[] vehicles
# HMAC-SHA256 of every other field, under the roadside key (fleet_contract/auth.py, docs/SECURITY.md);
# empty: unauthenticated, refused.
uint8[] mac
