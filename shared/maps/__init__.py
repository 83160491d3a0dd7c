"""Splat maps: `SplatMap` (3DGS parameters), PLY read/write, procedural scenes, map files.

    splatmap   SplatMap, the 3DGS parameters of a map, and quaternion helpers
    ply        3DGS PLY read / write
    digest     content digests (map_digest, base_digest: what the map store reports)
    mapformat  the map file format (one memory-mappable file of named arrays)
    mapfile    the host's map directory: verified, read-only version, base and derived files
    scenes/    procedural and trained-like scenes, the real donut, make_scene
    source     MapSource + load_map: the one way a process loads "the map"
    data       where data files are ($SPLATPILOT_DATA, else <repo>/data)

May import: numpy, scipy, `shared.osutil`, `shared.params`. Nothing else of the project.
"""
