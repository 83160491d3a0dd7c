"""Splat maps: `SplatMap` (3DGS parameters), PLY read/write, procedural scenes.

May import: numpy, scipy, `shared.params`. Nothing else of the project.
"""
