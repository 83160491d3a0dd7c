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


def clear_stale_numba_cache(kernel_file: str, deps: Sequence[str]) -> bool:
    """Delete `kernel_file`'s numba disk cache (cache=True) when a module it compiles in has changed.

    numba keys that cache on the kernel file's own timestamp only, so after an edit of a module whose njit
    functions or constants the kernels use (`deps`: module names, already imported), the old machine code
    stays in use. The sources of `deps` are hashed into a stamp beside the cache; when the stamp differs (or
    is missing), the kernel file's index and data files go and numba compiles afresh. The in-tree
    __pycache__ and NUMBA_CACHE_DIR are handled; a directory that cannot be written is left alone (numba
    cannot cache there either). Returns True when it deleted anything."""
    src = Path(kernel_file).resolve()
    h = hashlib.sha256()
    for name in deps:
        mod = sys.modules[name]
        h.update(name.encode() + b"\0" + Path(str(mod.__file__)).read_bytes())
    digest = h.hexdigest()

    def put_digest(fh: BinaryIO) -> None:
        fh.write(digest.encode())

    dirs = [src.parent / "__pycache__"]
    user = os.environ.get("NUMBA_CACHE_DIR")
    if user:  # numba's _UserProvidedCacheLocator: the source's directory, made relative, under it
        dirs.append(Path(user) / os.path.splitdrive(str(src.parent))[1].lstrip(os.sep))
    cleared = False
    for d in dirs:
        stamp = d / f"{src.stem}.deps"
        with contextlib.suppress(OSError):
            if stamp.read_text() == digest:
                continue
        if not d.is_dir():
            continue
        for f in [*d.glob(f"{src.stem}.*.nbi"), *d.glob(f"{src.stem}.*.nbc")]:
            with contextlib.suppress(OSError):  # another process may have removed it (numba copes)
                f.unlink()
                cleared = True
        with contextlib.suppress(OSError):
            atomic_write(stamp, put_digest)
    return cleared
