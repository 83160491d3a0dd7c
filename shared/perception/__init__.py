"""Perception: camera, torch rasteriser (with a per-pixel reference), the fused numba
rasteriser + Fisher, closed-form Fisher information, risk-aware EIG / NBV / ascent
directions, and the map belief that observations update.

May import: numpy, scipy, numba, torch, `shared.params`, `shared.maps`, `shared.safety`.
"""
