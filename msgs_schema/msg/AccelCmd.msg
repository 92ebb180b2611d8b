# An acceleration command from the controller of one slot, published on /av/slot_<k>/accel_cmd.

# Episode index within the run (0-based); steps restart at 0 each episode.
uint32 episode
# The control step whose observation this command answers.
uint64 step
# SUMO vehicle id the controller believes is bound to its slot.
string vehicle_id
# Controller slot that produced the command.
uint32 slot
# Requested longitudinal acceleration (m/s^2); the bridge rejects a non-finite value or one outside the
# action bounds [-1.5, 1.5] (counted as nonfinite / out_of_range) and never clips it.
float64 accel
# Content hash of the policy checkpoint that produced the command.
string policy_hash
# Number of neighbour observations (excluding the vehicle's own) that entered the attention.
uint32 neighbours_used
# Per-node sequence number, incremented for every command the node publishes.
uint64 seq
