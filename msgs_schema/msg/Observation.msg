# One AV's observation at one control step, published by the bridge on /av/slot_<k>/observation.

# stamp: simulation time at the start of that step (the fleet's clock); frame_id: "map".
std_msgs/Header header

# Episode index within the run (0-based); steps restart at 0 each episode.
uint32 episode
# Control step this observation belongs to (0 = first step after reset).
uint64 step
# SUMO vehicle id of the AV bound to this slot.
string vehicle_id
# Controller slot the vehicle is bound to.
uint32 slot
# Distance along the road to the network exit (m); smaller is further ahead.
float64 position
# Speed (m/s).
float64 speed
# SUMO edge id the vehicle is on (internal edges start with ':').
string edge_id
# Lane index on that edge (0 = rightmost).
int32 lane_index
# Policy feature vector, in the order of feature_names (normalised, dimensionless).
float32[] features
# Names of the features, same length as features.
string[] feature_names
# HMAC-SHA256 of every other field, under the sender's key (fleet_contract/auth.py, docs/SECURITY.md);
# empty: unauthenticated, refused.
uint8[] mac
