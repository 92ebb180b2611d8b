# The fleet's identity and the policy it drives, published by the bridge on fleet/state (reliable,
# transient local, depth 1: a late joiner, such as a restarted controller, gets the newest one).

# stamp: the fleet's clock when it was published; frame_id: "map".
std_msgs/Header header
# Random id the bridge draws at start (32 hex digits): swap requests name it, so that a request
# captured in one run is refused by every other run.
string run_id
# Wall-clock time (ns since the Unix epoch) the bridge started; of two authentic states, the newer wins.
uint64 started_ns
# How many fleet-wide swaps the bridge has accepted in this run; grows with each one.
uint32 swaps
# The nonce of the newest swap request the fleet accepted (0: none): controllers refuse any request
# not above it, a restarted one included.
uint64 last_nonce
# The checkpoint (or controller spec) the fleet drives after its newest swap, and its content hash;
# empty before the first swap (every controller drives its launch policy).
string policy_path
string policy_hash
# Control step from which that policy drives (-1: the step after the swap was accepted).
int64 policy_from_step
# HMAC-SHA256 of every other field under the bridge's key (fleet_contract/auth.py).
uint8[] mac
