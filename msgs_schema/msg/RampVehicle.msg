# One vehicle a roadside unit sees on a ramp (an entry of RoadsideView).

# SUMO vehicle id.
string vehicle_id
# Which merge's ramp it is on (1 = Flow's merge, upstream first).
uint32 merge
# Distance along the road to the network exit (m), the frame of Observation.position.
float64 position
# Speed (m/s).
float64 speed
# Distance along its ramp to the merge point, the start of the merge's post edge (m, >= 0).
float64 merge_distance
