"""splatpilot's library: pure maths and formats, no service logic.

Subpackages, each importing only those listed before it (and `shared.params`):

    shared.maps        splat maps, PLY I/O, procedural scenes           numpy, scipy
    shared.safety      AV@R risk, barrier, robot models, CBF rows, QP   + numba, proxsuite (no torch, no zenoh)
    shared.perception  camera, rasteriser, Fisher, EIG, map belief      + torch
    shared.wire        message codec, keys, Zenoh config, service node  + msgpack, zenoh

`shared.params` (the one validated parameter table) sits at the top and imports nothing
of the project.
"""
