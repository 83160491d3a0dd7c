"""python -m services.map_store (--scene NAME | --ply PATH) [options]

    --scene tiny | --ply maps/garden.ply   the map (a procedural scene or a 3DGS PLY)
    --scene-seed 0
    --scale S --rotation w,x,y,z | r00,...,r22 --translation x,y,z   x_world = S R x + t
    --min-opacity 0.0                      drop fainter splats (default keeps all)
    --pos-var 0.0                          uniform initial belief variance [m^2] (0: none)
    --persist DIR                          state directory (version, pos_var); none: not persisted
    --max-region 200000                    most splats a region query returns
    --fuse-observations                    apply sim.observation messages as "observation" updates
    --robot r0 --prefix splatpilot --connect tcp/127.0.0.1:7447 [--zenoh-config FILE]
"""

from __future__ import annotations

import argparse
import logging
import sys

from services.map_store.service import MapStoreConfig, main
from shared.wire.mapwire import MapSource


def _floats(text: str | None) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        return tuple(float(v) for v in text.replace(" ", "").split(",") if v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def add_map_source_args(ap: argparse.ArgumentParser, required: bool = True) -> None:
    src = ap.add_mutually_exclusive_group(required=required)
    src.add_argument("--scene", help="procedural scene name (shared.maps.scenes.SCENE_NAMES)")
    src.add_argument("--ply", help="3DGS PLY file")
    ap.add_argument("--scene-seed", type=int, default=0)
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--rotation", type=_floats, default=None, help="w,x,y,z quaternion or 9 numbers (3x3 row-major)")
    ap.add_argument("--translation", type=_floats, default=None, help="x,y,z")
    ap.add_argument("--min-opacity", type=float, default=0.0)


def map_source_from_args(a: argparse.Namespace) -> MapSource:
    return MapSource(scene=a.scene, ply=a.ply, scene_seed=a.scene_seed, scale=a.scale, rotation=a.rotation,
                     translation=a.translation, min_opacity=a.min_opacity)


def parse_args(argv: list[str] | None = None) -> MapStoreConfig:
    ap = argparse.ArgumentParser(prog="python -m services.map_store", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_map_source_args(ap)
    ap.add_argument("--pos-var", type=float, default=0.0)
    ap.add_argument("--persist", default=None)
    ap.add_argument("--max-region", type=int, default=200_000)
    ap.add_argument("--version-hz", type=float, default=1.0)
    ap.add_argument("--fuse-observations", action="store_true")
    ap.add_argument("--robot", default="r0")
    ap.add_argument("--prefix", default="splatpilot")
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447", help="comma-separated Zenoh endpoints")
    ap.add_argument("--zenoh-config", default=None)
    a = ap.parse_args(argv)
    try:
        return MapStoreConfig(
            source=map_source_from_args(a), persist_dir=a.persist, initial_pos_var=a.pos_var,
            max_region_splats=a.max_region, version_hz=a.version_hz, fuse_observations=a.fuse_observations, robot=a.robot, prefix=a.prefix,
            connect=[e.strip() for e in a.connect.split(",") if e.strip()], zenoh_config_file=a.zenoh_config,
        )
    except ValueError as e:
        ap.error(str(e))


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(main(parse_args()))
