"""The map arguments of `splatpilot demo`, `up` (and their checks): a built-in scene (--scene)
or your own PLY (--ply FILE --scale S --translate X,Y,Z, x_world = scale * x_file + translate);
the scene they load, the start and goal derived from it, and the graph vars that make the map
store and the simulator load the same PLY."""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path

import numpy as np


def parse_xyz(text: str | None, what: str = "--translate") -> tuple[float, float, float] | None:
    """"X,Y,Z" -> three finite floats (None for None or ""); ValueError naming `what` otherwise."""
    if text is None or not text.strip():
        return None
    try:
        v = tuple(float(t) for t in text.replace(" ", "").split(","))
    except ValueError:
        v = ()
    if len(v) != 3 or not all(np.isfinite(v)):
        raise ValueError(f"{what}: expected X,Y,Z (three finite numbers), got {text!r}")
    return (v[0], v[1], v[2])


def load_scene(scene: str | None, ply: str | None = None, scale: float = 1.0,
               translate: tuple[float, float, float] | None = None, seed: int = 0):  # -> shared.maps.scenes.Scene
    """The built-in scene, or a PLY moved by scale and translation (x_world = scale * x_file + t) wrapped
    as a Scene (shared.maps.scenes.scene_from_map), as the graph's map store loads it."""
    from shared.maps.scenes import make_scene, scene_from_map

    if ply is None:
        return make_scene(scene or "stonehenge", seed=seed)
    from shared.maps.ply import read_ply

    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"--scale: expected a positive number, got {scale}")
    m = read_ply(ply, scale=scale, translation=None if translate is None else np.asarray(translate))
    return scene_from_map(Path(ply).stem, m)


def start_goal(sc, seed: int = 0) -> tuple[list[float], list[float]]:
    """A start and a goal derived from the scene: the ends of a diameter of its start circle, at its
    fly height, clear of every splat (shared.maps.scenes.antipodal_pairs)."""
    from shared.maps.scenes import antipodal_pairs

    starts, goals = antipodal_pairs(sc, 1, seed=seed)
    return [round(float(v), 3) for v in starts[0]], [round(float(v), 3) for v in goals[0]]


def map_sets(ply: str | None, scale: float = 1.0, translate: tuple[float, float, float] | None = None) -> list[str]:
    """The graph vars (--set KEY=VALUE) that make map store and simulator load `ply` (deploy/graph.toml)."""
    if ply is None:
        return []
    t = "" if translate is None else ",".join(f"{v:g}" for v in translate)
    return ["scene=", f"ply={Path(ply).resolve()}", f"ply_scale={scale:g}", f"ply_translation={t}"]


# ----------------------------------------------------------------------------- argparse


def scene_name(text: str) -> str:
    """argparse type of --scene: a name of shared.maps.scenes.ALL_SCENE_NAMES."""
    from shared.maps.scenes import ALL_SCENE_NAMES

    if text not in ALL_SCENE_NAMES:
        raise argparse.ArgumentTypeError(f"unknown scene {text!r}; expected one of {', '.join(ALL_SCENE_NAMES)}")
    return text


# the options that take a point or a vector: a value that begins with a minus sign ("-1,0,1") is one
# argparse would take for an option (it knows only single negative numbers)
COORD_OPTIONS = ("--start", "--goal", "--translate")
_NUMBER_LIST = re.compile(r"^-\s*[0-9.][0-9.eE+\-\s]*(,\s*[-+]?[0-9.][0-9.eE+\-\s]*)*$")


def join_negative_coords(argv: list[str]) -> list[str]:
    """`--start -1,0,1` -> `--start=-1,0,1` for every option of COORD_OPTIONS (so a coordinate that
    begins with a minus sign works with a space as with `=`); every other token is left as it is.
    Nothing after a bare `--` is touched."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        if tok == "--":
            out.extend(argv[i:])
            break
        if tok in COORD_OPTIONS and i + 1 < len(argv) and _NUMBER_LIST.match(argv[i + 1]):
            out.append(f"{tok}={argv[i + 1]}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def xyz(text: str) -> tuple[float, float, float] | None:
    """argparse type of --translate: parse_xyz with argparse's error."""
    try:
        return parse_xyz(text, "X,Y,Z")
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_map_args(p: argparse.ArgumentParser, scene_default: str | None) -> None:
    """--scene | --ply, and --scale, --translate for the PLY."""
    src = p.add_mutually_exclusive_group()
    src.add_argument("--scene", default=scene_default, type=scene_name,
                     help=f"a built-in scene (default: {scene_default or 'the graph var, stonehenge'})")
    src.add_argument("--ply", default=None, help="your own 3DGS PLY instead (docs/guide/own_scene.md)")
    p.add_argument("--scale", type=float, default=1.0, help="with --ply: x_world = scale * x_file + translate")
    p.add_argument("--translate", type=xyz, default=None, metavar="X,Y,Z",
                   help="with --ply: the translation [m] after scaling")


def map_problem(a: argparse.Namespace) -> str | None:
    """--scale/--translate without --ply, a bad scale, a PLY that is not a file: the message, else None."""
    if a.ply is None and (a.scale != 1.0 or a.translate is not None):
        return "--scale and --translate apply to --ply (a built-in scene is already in metres)"
    if not (math.isfinite(a.scale) and a.scale > 0):
        return f"--scale: expected a positive number, got {a.scale}"
    if a.ply is not None and not Path(a.ply).is_file():
        return f"--ply {a.ply}: no such file"
    return None
