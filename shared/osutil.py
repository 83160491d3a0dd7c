"""Small operating-system helpers that every layer shares: one of each.

- `atomic_write`: a file a reader sees whole or not at all (temp file, fsync, rename, directory fsync).
- `free_port`: a free TCP port on 127.0.0.1, for tests, the supervisor and the CLI.
- `EXIT_CONFIG`: the exit status of a configuration error, which the supervisor never restarts.
- `clear_stale_numba_cache`: drops a kernel module's numba disk cache when a module it compiles in has changed.

Imports the standard library only, so any module of the project may import it.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import socket
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import BinaryIO

# sysexits.h EX_CONFIG: a configuration error (bad arguments, unknown scene, missing file); restarting cannot help
EXIT_CONFIG = 78


def atomic_write(path: Path, write: Callable[[BinaryIO], None], mode: int | None = None) -> None:
    """Write a file so that a reader sees the old one or the whole new one, never a torn one:
    `write(f)` into a temporary file in the same directory, fsync, chmod `mode` (if given),
    rename over `path`, fsync the directory. The temporary file is removed on any failure."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        if mode is not None:
            os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on `host` now (the OS's choice; another process may take it before use)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _numba_cache_dirs(kernel_file: str) -> list[Path]:
    """Where numba may keep `kernel_file`'s disk cache: the in-tree __pycache__, and under NUMBA_CACHE_DIR or
    numba's user-wide folder (~/.cache/numba on Linux) the subfolder numba names after the source's directory
    (numba.core.caching._CacheLocator.get_suitable_cache_subpath: "<dir name>_<sha1 of its absolute path>")."""
    parent = os.path.dirname(os.path.abspath(kernel_file))
    sub = f"{os.path.basename(parent)}_{hashlib.sha1(parent.encode()).hexdigest()}"
    dirs = [Path(parent) / "__pycache__"]
    user = os.environ.get("NUMBA_CACHE_DIR")
    if user:
        dirs.append(Path(user) / sub)
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    dirs.append(Path(xdg) / "numba" / sub)
    return dirs


def clear_stale_numba_cache(kernel_file: str, deps: Sequence[str]) -> bool:
    """Delete `kernel_file`'s numba disk cache (cache=True) when a module it compiles in has changed.

    numba keys that cache on the kernel file's own source only, so after an edit of a module whose njit
    functions or constants the kernels use (`deps`: module names, already imported), the old machine code
    stays in use. The sources of `deps` are hashed into a stamp beside the cache; when the stamp differs (or
    is missing), the kernel file's index and data files go and numba compiles afresh. Every folder numba may
    use is handled (`_numba_cache_dirs`); one that cannot be written is left alone (numba cannot cache there
    either), and the stamp is written only once every stale file is gone. Processes that start together at
    most compile twice (numba copes with files removed under it); a process still running the old code may
    save a new signature's stale machine code after the stamp was written (restart such processes after an
    edit). Returns True when it deleted anything."""
    src_stem = Path(kernel_file).stem
    h = hashlib.sha256()
    for name in deps:
        mod = sys.modules[name]
        h.update(name.encode() + b"\0" + Path(str(mod.__file__)).read_bytes())
    digest = h.hexdigest().encode()

    def put_digest(fh: BinaryIO) -> None:
        fh.write(digest)

    cleared = False
    for d in _numba_cache_dirs(kernel_file):
        stamp = d / f"{src_stem}.deps"
        with contextlib.suppress(OSError):
            if stamp.read_bytes() == digest:
                continue
        if not d.is_dir():
            continue
        all_gone = True
        for f in [*d.glob(f"{src_stem}.*.nbi"), *d.glob(f"{src_stem}.*.nbc")]:
            try:
                f.unlink()
                cleared = True
            except FileNotFoundError:  # another process removed it first (numba copes)
                pass
            except OSError:
                all_gone = False
        if all_gone:  # a stamp over a stale file that could not go would hide it for good
            with contextlib.suppress(OSError):
                atomic_write(stamp, put_digest)
    return cleared
