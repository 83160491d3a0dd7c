"""Where the project's data files are (the real Mip-Splatting donut, ...): one setting.

`$SPLATPILOT_DATA` names a directory; without it, `<repo>/data` (the checkout's own data
folder; never a path outside the repository). A file is `data_path(name)`, e.g.
`data_path(DONUT_PLY_NAME)` = `$SPLATPILOT_DATA/donut_mip_splatting.ply`. Data files are not in
git (see data/README.md): `missing_reason(name)` says, in one line, why one is not there and how
to point at it (the reason a test that needs it skips with), and `require_data(name)` raises
FileNotFoundError with it.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["DATA_ENV", "DEFAULT_DATA_DIR", "DONUT_PLY_NAME", "data_dir", "data_path", "missing_reason",
           "require_data"]

DATA_ENV = "SPLATPILOT_DATA"
DEFAULT_DATA_DIR = Path(__file__).resolve().parents[2] / "data"  # <repo>/data
DONUT_PLY_NAME = "donut_mip_splatting.ply"  # the real capture: 45,624 splats, 2.5 MB (its LICENSE beside it)


def data_dir() -> Path:
    """$SPLATPILOT_DATA (made absolute), else <repo>/data."""
    d = os.environ.get(DATA_ENV, "").strip()
    return Path(d).expanduser().resolve() if d else DEFAULT_DATA_DIR


def data_path(name: str) -> Path:
    """The path of data file `name` (which may be absent: see missing_reason)."""
    if not name or Path(name).is_absolute() or ".." in Path(name).parts:
        raise ValueError(f"data file: expected a name inside the data directory, got {name!r}")
    return data_dir() / name


def missing_reason(name: str) -> str | None:
    """None when data file `name` is there, else why not and how to point at it (one line)."""
    p = data_path(name)
    if p.is_file():
        return None
    return f"{name} not found: set {DATA_ENV}=<dir> (see data/README.md); looked for {p}"


def require_data(name: str) -> Path:
    """The path of data file `name`; FileNotFoundError (missing_reason) when it is absent."""
    reason = missing_reason(name)
    if reason is not None:
        raise FileNotFoundError(reason)
    return data_path(name)
