# One binding of a controller slot to a SUMO vehicle.

# Controller slot.
uint32 slot
# SUMO vehicle id bound to the slot.
string vehicle_id
