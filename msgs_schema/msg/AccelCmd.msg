# An acceleration command from the controller of one slot, published on /av/slot_<k>/accel_cmd.

# stamp: simulation time of the step it answers (the stamp of that step's observation); frame_id: "map".
std_msgs/Header header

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
# Sequence number of the sending node: starts at microseconds since the epoch and grows with every
# command, so the bridge refuses a replayed (not greater) one, even after the node restarts.
uint64 seq
# HMAC-SHA256 of every other field, under the sender's key (fleet_contract/auth.py, docs/SECURITY.md);
# empty: unauthenticated, refused.
uint8[] mac
