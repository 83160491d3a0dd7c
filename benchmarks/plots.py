"""Redraw an experiment's plots from its committed results (plots are not kept in git).

    python -m benchmarks.plots case23 [--series FILE ...] [--out DIR]

case23: every docs/experiments/case23/series/<scene>_series<suffix>.json (the time series a run
wrote) is drawn by benchmarks.case23.plot into docs/experiments/case23/plots/ (ignored by git):
<scene>_<row><suffix>.png, <scene>_barriers<suffix>.png and <scene>_paths<suffix>.png, as the run
drew them. A scene whose map cannot be built here (the real donut needs its PLY) is skipped
with the reason.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from benchmarks.case23 import SETUPS, load_setup, plot
from benchmarks.results import EXPERIMENTS

CASE23 = EXPERIMENTS / "case23"


def scene_of(series: Path, scenes: list[str]) -> tuple[str, str]:
    """(scene, suffix) of `<scene>_series<suffix>.json`: the longest scene name that fits."""
    for scene in sorted(scenes, key=len, reverse=True):
        head = f"{scene}_series"
        if series.stem.startswith(head):
            return scene, series.stem[len(head):]
    raise ValueError(f"{series.name}: no case23 scene of that name")


def case23(series_files: list[Path], out: Path) -> list[str]:
    out.mkdir(parents=True, exist_ok=True)
    drawn: list[str] = []
    for f in series_files:
        scene, suffix = scene_of(f, list(SETUPS))
        try:
            gt, height, _ = load_setup(SETUPS[scene])
        except (OSError, ValueError) as e:
            print(f"{f.name}: skipped ({scene}: {e})", file=sys.stderr)
            continue
        drawn += plot(scene, gt, height, json.loads(f.read_text()), out, suffix)
        print(f"{f.name}: drew {len(drawn)} plots so far", flush=True)
    return drawn


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("experiment", choices=["case23"])
    ap.add_argument("--series", nargs="+", default=None, help="series files (default: every one of the experiment)")
    ap.add_argument("--out", default=None, help="output folder (default docs/experiments/<experiment>/plots)")
    a = ap.parse_args(argv)
    files = [Path(s) for s in a.series] if a.series else sorted((CASE23 / "series").glob("*_series*.json"))
    drawn = case23(files, Path(a.out) if a.out else CASE23 / "plots")
    print(f"plots: wrote {len(drawn)} files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
