"""python -m services.map_store (--scene NAME | --ply PATH) [options]

    --scene tiny | --ply maps/garden.ply   the map (a procedural scene or a 3DGS PLY)
    --scene-seed 0
    --scale S --rotation w,x,y,z | r00,...,r22 --translation x,y,z   x_world = S R x + t
    --min-opacity 0.0                      drop fainter splats (default keeps all)
    --pos-var 0.0                          uniform initial belief variance [m^2] (0: none)
    --persist DIR                          state directory (version, pos_var); none: not persisted
    --max-region 200000                    most splats a region query returns
    --map-dir DIR                          host map directory: every version as a memory-mappable file
                                           (default $SPLATPILOT_MAP_DIR, else $SPLATPILOT_LOG_DIR/maps;
                                           "" or "off": none)
    --keep-versions 3                      version files kept in the map dir (older ones removed)
    --fuse-observations                    apply sim.observation messages as "observation" updates
    --site site                            a fleet's one map: keys <prefix>/<site>/map/*, every robot's observations
    --robot r0 --prefix splatpilot --connect tcp/127.0.0.1:7447 [--zenoh-config FILE]
"""

from __future__ import annotations

import argparse

from services.common import add_map_source_args, add_node_args, config_from_args, map_source_from_args, run
from services.map_store.service import MapStoreConfig, main


def parse_args(argv: list[str] | None = None) -> MapStoreConfig:
    ap = argparse.ArgumentParser(prog="python -m services.map_store", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_map_source_args(ap)
    ap.add_argument("--pos-var", type=float, default=0.0)
    ap.add_argument("--persist", default=None)
    ap.add_argument("--max-region", type=int, default=200_000)
    ap.add_argument("--version-hz", type=float, default=1.0)
    ap.add_argument("--fuse-observations", action="store_true")
    ap.add_argument("--map-dir", default=None)
    ap.add_argument("--keep-versions", type=int, default=3)
    ap.add_argument("--site", default=None)
    add_node_args(ap, prefix=True, zenoh_config=True)
    a = ap.parse_args(argv)
    try:
        return config_from_args(
            MapStoreConfig, a,
            source=map_source_from_args(a),
            persist_dir=a.persist,
            initial_pos_var=a.pos_var,
            max_region_splats=a.max_region,
            map_dir=None if a.map_dir is None else ("" if a.map_dir.strip().lower() in ("", "off") else a.map_dir),
            site=a.site or None,
        )
    except ValueError as e:
        ap.error(str(e))


if __name__ == "__main__":
    run(main, parse_args)
