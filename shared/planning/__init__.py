"""Planning: routes through the free space of the AV@R risk field, and a tracker for them.

    grid     RiskGrid: the soft-min risk h on a voxel grid (splat-driven, numba), free mask,
             clearance; built once per map version and parameter set
    search   A* on the grid (26-connected, clearance-weighted), numba
    path     Plan / plan_path: shortcut, smoothing, speed profile, validation against the
             exact barrier, reasons when no path exists
    tracker  PathTracker: the nominal input that follows a plan (carrot + speed profile)

May import: numpy, scipy, numba, `shared.params`, `shared.maps`, `shared.safety`.
Must not import torch or zenoh.
"""
