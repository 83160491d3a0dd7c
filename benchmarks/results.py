"""Where a benchmark writes its results: docs/experiments/<experiment>/ (see docs/experiments/README.md).

    docs/experiments/<experiment>/latest.json        the newest full run (and latest.md where the benchmark
                                                    writes a table beside it)
    docs/experiments/<experiment>/quick/latest.json  the newest --quick run (a smoke run never replaces a full one)
    docs/experiments/<experiment>/named/<stem>.json  a run given its own stem (parts of a merge, one-off rows)
    docs/experiments/<experiment>/archive/<commit>.json  superseded runs, named by the commit they ran on

`archive_previous(path)` moves the latest.json (and latest.md) a new run is about to replace into
archive/<commit of that run>.json, once per process (a benchmark that rewrites its file after every
row archives the run before it, not its own first rows). Plots are not kept: `python -m
benchmarks.plots <experiment>` redraws them from the results.
"""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks.provenance import ROOT

EXPERIMENTS = ROOT / "docs" / "experiments"
_archived: set[Path] = set()


def latest(experiment: str, quick: bool = False) -> Path:
    """docs/experiments/<experiment>/latest.json, or quick/latest.json for a --quick run."""
    return EXPERIMENTS / experiment / ("quick" if quick else "") / "latest.json"


def stem_path(base: Path, experiment: str, stem: str, suffix: str = ".json") -> Path:
    """The file of a run named by `stem` under an experiment folder `base`: `<experiment>` is
    latest, `<experiment>_quick` quick/latest, any other stem named/<stem>; an absolute stem is
    used as it is (tests write to a temporary folder)."""
    if Path(stem).is_absolute():
        return Path(stem).with_suffix(suffix)
    if stem == experiment:
        return base / f"latest{suffix}"
    if stem == f"{experiment}_quick":
        return base / "quick" / f"latest{suffix}"
    return base / "named" / f"{stem}{suffix}"


def _commit_of(path: Path) -> str:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return "unknown"
    commit = str(doc.get("commit") or "unknown") if isinstance(doc, dict) else "unknown"
    return commit.split("+")[0][:7] + ("-dirty" if commit.endswith("+dirty") else "")


def archive_previous(path: Path) -> Path | None:
    """Before a run replaces `path` (a latest.json): move the run there (and its latest.md) to
    archive/<its commit>.json (-2, -3, ... if that name is taken). Once per path per process;
    other names are left alone. Returns the archived JSON's new path, if any."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.name != "latest.json" or path in _archived:
        return None
    _archived.add(path)
    if not path.exists():
        return None
    arch = path.parent / "archive"
    arch.mkdir(exist_ok=True)
    name, n = _commit_of(path), 1
    while (arch / f"{name}{'' if n == 1 else f'-{n}'}.json").exists():
        n += 1
    dest = arch / f"{name}{'' if n == 1 else f'-{n}'}.json"
    path.replace(dest)
    md = path.with_suffix(".md")
    if md.exists():
        md.replace(dest.with_suffix(".md"))
    return dest
