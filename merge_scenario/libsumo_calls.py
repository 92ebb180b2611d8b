"""The libsumo functions MergeSimulation calls every step, bound to libsumo's SWIG core.

A step calls them 50-100 times (four getters per AV, one getSpeed per vehicle), so the Python
wrapper each public function adds is a large share of the step's cost (``avfleet bench --sections
overhead``)."""

from __future__ import annotations

from types import ModuleType, SimpleNamespace

# Hot-loop libsumo calls: attribute name -> (libsumo domain, function).
HOT_CALLS = {
    "ids": ("vehicle", "getIDList"), "speed": ("vehicle", "getSpeed"),
    "lane": ("vehicle", "getLaneID"), "pos": ("vehicle", "getLanePosition"),
    "leader": ("vehicle", "getLeader"), "follower": ("vehicle", "getFollower"),
    "type_id": ("vehicle", "getTypeID"), "set_speed_mode": ("vehicle", "setSpeedMode"),
    "set_lc_mode": ("vehicle", "setLaneChangeMode"), "slow_down": ("vehicle", "slowDown"),
    "departed": ("simulation", "getDepartedIDList"), "arrived": ("simulation", "getArrivedIDList"),
    "colliding": ("simulation", "getCollidingVehiclesNumber"),
    "collisions": ("simulation", "getCollisions"), "time": ("simulation", "getTime"),
    "pending": ("simulation", "getPendingVehicles"), "route": ("vehicle", "getRouteID"),
}


def fast_calls(libsumo: ModuleType) -> SimpleNamespace:
    """The libsumo functions of the hot loop, bound to libsumo's SWIG core functions.

    libsumo.vehicle.getSpeed(v) is a Python staticmethod that only forwards to
    libsumo._libsumo.vehicle_getSpeed(v); calling the core directly halves the cost of the
    ~50-100 calls per step. getLeader's wrapper also turns ("", -1) into None; the core does not.
    Falls back to the public methods if a future libsumo lays its core out differently."""
    core = getattr(libsumo, "_libsumo", None)
    out = {}
    for attr, (domain, name) in HOT_CALLS.items():
        fn = getattr(core, f"{domain}_{name}", None) if core is not None else None
        if fn is None:
            fn = getattr(getattr(libsumo, domain), name)
            if name == "getLeader":
                fn = lambda vid, dist, _f=fn: _f(vid, dist) or ("", -1.0)  # noqa: E731
        out[attr] = fn
    # simulationStep stays the public one: it also runs libsumo's step listeners.
    out["step"] = libsumo.simulationStep
    return SimpleNamespace(**out)
