"""Small operating-system helpers that every layer shares: one of each.

- `atomic_write`: a file a reader sees whole or not at all (temp file, fsync, rename, directory fsync).
- `free_port`: a free TCP port on 127.0.0.1, for tests, the supervisor and the CLI.
- `EXIT_CONFIG`: the exit status of a configuration error, which the supervisor never restarts.

Imports the standard library only, so any module of the project may import it.
"""

from __future__ import annotations

import contextlib
import os
import socket
import tempfile
from collections.abc import Callable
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
