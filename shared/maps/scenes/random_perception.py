"""Scenes drawn at random for the perception benchmark (issue 34): nobody designed them for the rows.

Two families, each deterministic per seed (`random_case(family, seed)`):

- "procedural": a ground patch, a start near x = -2.5 and a goal near x = +2.5 (y jittered), and 2 or 3
  obstacles drawn from three kinds placed relative to the straight start-goal segment:
  - beside: a wall along the route, its face 0.45-0.9 m to one side, 1.5-3 m long;
  - ahead: a pillar on the route (radius 0.15-0.35 m, up to 0.15 m off the line): the route goes round it;
  - across: a wall across the route, 5 m long, with a 0.9-1.3 m door up to 0.6 m off the line.
  Obstacles keep 0.7 m from the start and the goal; a draw that overlaps another obstacle is redrawn.
  Walls are 1.2 m high (above the 0.6 m fly height, fewer splats than 2 m walls).
- "donut": the real Mip-Splatting donut x20 (make_scene("donut")) with a random start/goal pair: the start
  at radius 2.5-3.2 m and a random bearing, the goal at radius 2.5-3.2 m and a bearing 0.55-1.0 pi away on a
  random side, so the route runs round the ring at whatever clearance the planner finds.

The scene of a procedural case is make_scene("random_perception", seed); its start/goal come from the same draw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.maps.scenes.builder import DENSITY, Scene, SceneBuilder
from shared.maps.scenes.primitives import BURY, GRASS, Box, Cylinder, Rect, rot_z

FAMILIES = ("procedural", "donut")
KINDS = ("beside", "ahead", "across")
WALL_HEIGHT = 1.2  # [m]
WALL_THICKNESS = 0.2  # [m]
END_CLEARANCE = 0.7  # obstacles keep this far from the start and the goal [m]
FLY_HEIGHT = 0.6  # procedural scenes [m]
WORKSPACE = (7.5, 6.0)  # the ground patch (x, y extent) the procedural routes lie in, centred on the origin [m]
_WALL_RGB = (0.7, 0.68, 0.62)
_PILLAR_RGB = (0.6, 0.45, 0.35)


@dataclass(frozen=True)
class Obstacle:
    kind: str  # one of KINDS
    center: tuple[float, float]  # x, y of the wall segment's / pillar's centre
    yaw: float  # the wall's long axis [rad] (pillars: 0)
    length: float  # wall length [m] (pillars: 0)
    radius: float = 0.0  # pillar radius [m]
    door: tuple[float, float] | None = None  # across walls: (offset of the door centre along the wall, width)


@dataclass(frozen=True)
class RandomCase:
    family: str
    seed: int
    start: tuple[float, float, float]  # x, y, heading (towards the goal)
    goal: tuple[float, float]
    obstacles: tuple[Obstacle, ...] = ()  # procedural only

    @property
    def kinds(self) -> tuple[str, ...]:
        return tuple(o.kind for o in self.obstacles)


def _footprint(o: Obstacle) -> list[tuple[np.ndarray, np.ndarray]]:
    """The obstacle's solid parts as segments (a, b) in the plane, for the clearance checks."""
    c = np.array(o.center)
    if o.kind == "ahead":
        return [(c, c)]
    u = np.array([math.cos(o.yaw), math.sin(o.yaw)])
    if o.door is None:
        return [(c - u * o.length / 2, c + u * o.length / 2)]
    off, w = o.door
    return [(c - u * o.length / 2, c + u * (off - w / 2)), (c + u * (off + w / 2), c + u * o.length / 2)]


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = 0.0 if float(ab @ ab) == 0 else float(np.clip((p - a) @ ab / (ab @ ab), 0, 1))
    return float(np.linalg.norm(p - (a + t * ab)))


def _pad(o: Obstacle) -> float:
    return o.radius if o.kind == "ahead" else WALL_THICKNESS / 2


def _draw_obstacle(rng: np.random.Generator, kind: str, a: np.ndarray, b: np.ndarray) -> Obstacle:
    d = b - a
    L = float(np.linalg.norm(d))
    u, n = d / L, np.array([-d[1], d[0]]) / L
    yaw = math.atan2(u[1], u[0])
    t = rng.uniform(0.3, 0.7)
    base = a + t * L * u
    if kind == "beside":
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        face = rng.uniform(0.45, 0.9)
        c = base + side * (face + WALL_THICKNESS / 2) * n
        return Obstacle("beside", (float(c[0]), float(c[1])), yaw, float(rng.uniform(1.5, 3.0)))
    if kind == "ahead":
        c = base + rng.uniform(-0.15, 0.15) * n
        return Obstacle("ahead", (float(c[0]), float(c[1])), 0.0, 0.0, radius=float(rng.uniform(0.15, 0.35)))
    width = float(rng.uniform(0.9, 1.3))
    off = float(rng.uniform(-0.6, 0.6))
    return Obstacle("across", (float(base[0]), float(base[1])), yaw + math.pi / 2, 5.0, door=(off, width))


def _procedural(seed: int) -> RandomCase:
    rng = np.random.default_rng([34, seed])
    a = np.array([rng.uniform(-2.8, -2.2), rng.uniform(-0.4, 0.4)])
    b = np.array([rng.uniform(2.2, 2.8), rng.uniform(-0.4, 0.4)])
    n_obs = int(rng.integers(2, 4))
    kinds = [str(k) for k in rng.choice(KINDS, size=n_obs)]
    # at most one wall across: two in 5 m leave no room to turn between them (the later ones stand beside)
    kinds = [k if k != "across" or kinds.index("across") == i else "beside" for i, k in enumerate(kinds)]
    obstacles: list[Obstacle] = []
    for kind in kinds:
        for _ in range(200):
            o = _draw_obstacle(rng, kind, a, b)
            segs = _footprint(o)
            if any(_seg_dist(p, s0, s1) < END_CLEARANCE + _pad(o) for p in (a, b) for s0, s1 in segs):
                continue
            # no overlap with the obstacles already placed (0.6 m apart: room for the robot between)
            if any(_seg_dist(q0, s0, s1) < 0.6 + _pad(o) + _pad(other) or _seg_dist(s0, q0, q1) < 0.6 + _pad(o)
                   + _pad(other) for other in obstacles for q0, q1 in _footprint(other) for s0, s1 in segs):
                continue
            obstacles.append(o)
            break
    d = b - a
    return RandomCase("procedural", seed, (float(a[0]), float(a[1]), math.atan2(d[1], d[0])),
                      (float(b[0]), float(b[1])), tuple(obstacles))


def _donut(seed: int) -> RandomCase:
    rng = np.random.default_rng([3434, seed])
    th = rng.uniform(0, 2 * math.pi)
    r_s, r_g = rng.uniform(2.5, 3.2), rng.uniform(2.5, 3.2)
    dth = (1.0 if rng.uniform() < 0.5 else -1.0) * rng.uniform(0.55, 1.0) * math.pi
    a = np.array([r_s * math.cos(th), r_s * math.sin(th)])
    b = np.array([r_g * math.cos(th + dth), r_g * math.sin(th + dth)])
    d = b - a
    return RandomCase("donut", seed, (float(a[0]), float(a[1]), math.atan2(d[1], d[0])), (float(b[0]), float(b[1])))


def random_case(family: str, seed: int) -> RandomCase:
    """The case (start, goal, obstacles) of `family` drawn from `seed` (deterministic)."""
    if family not in FAMILIES:
        raise ValueError(f"family: expected one of {list(FAMILIES)}, got {family!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    return _procedural(int(seed)) if family == "procedural" else _donut(int(seed))


def workspace_pad(means: np.ndarray, minimum: float = 2.0) -> float:
    """The planner's grid pad (PlanOptions.pad) that makes its grid cover the procedural WORKSPACE around the
    splats `means` [N, 3]: without ground the splats span only the obstacles, and a goal beyond them by more
    than the default pad was refused as outside the map (seeds 1, 3 and 21 of the first run)."""
    m = np.asarray(means, dtype=np.float64)
    half = np.array(WORKSPACE) / 2
    # the pad reaches from the splats' bounds out to the workspace's on every side
    need = max(float(np.max(m[:, :2].min(axis=0) + half)), float(np.max(half - m[:, :2].max(axis=0))), 0.0)
    return max(minimum, need)


def random_perception_scene(seed: int = 0, *, density: float = DENSITY, fly_height: float = FLY_HEIGHT,
                            ground: bool = False) -> Scene:
    """The procedural case `seed`'s scene (make_scene("random_perception", seed)). No ground by default: it is
    no obstacle for a robot at the fly height and would be 80% of the splats (and of the views' cost)."""
    case = random_case("procedural", seed)
    b = SceneBuilder(seed + 1, density)
    if ground:
        b.add(Rect((0.0, 0.0, 0.0), WORKSPACE), GRASS, ground=True)
    z_c, z_size = (WALL_HEIGHT - BURY) / 2, WALL_HEIGHT + BURY
    for o in case.obstacles:
        if o.kind == "ahead":
            b.add(Cylinder((o.center[0], o.center[1], z_c), o.radius, z_size, caps=(False, True)), _PILLAR_RGB)
            continue
        for s0, s1 in _footprint(o):
            c, ln = (s0 + s1) / 2, float(np.linalg.norm(s1 - s0))
            if ln < 0.05:
                continue
            b.add(Box((float(c[0]), float(c[1]), z_c), (ln, WALL_THICKNESS, z_size), R=rot_z(o.yaw), bottom=False),
                  _WALL_RGB)
    ends = np.array([[case.start[0], case.start[1], fly_height], [case.goal[0], case.goal[1], fly_height]])
    keep = np.concatenate([np.linspace(ends[0], ends[1], 100)])
    return b.build("random_perception", fly_height=fly_height, start_radius=3.0, keep_out=keep,
                   description=f"random perception scene {seed}: {', '.join(case.kinds)} "
                               f"(start {case.start[:2]}, goal {case.goal})")
