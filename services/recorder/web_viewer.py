"""The recorder's live view: the rerun web viewer of the installed wheel, served from a child
process on 127.0.0.1 and connected to the recording's gRPC server (services/recorder/segments.py,
open_recording)."""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Any

from shared.osutil import free_port

LOOPBACK = "127.0.0.1"  # the live view's servers listen here only


def rerun_cli_path() -> str:
    """The rerun binary of the installed wheel (rerun_cli/rerun; $RERUN_CLI_PATH overrides),
    started directly: the `rerun` script is a Python wrapper whose child would outlive a
    signal sent to the wrapper."""
    import importlib.util
    import os

    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override
    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("the rerun_cli package (part of rerun-sdk) is not installed")
    exe = Path(list(spec.submodule_search_locations)[0]) / "rerun"
    if not exe.is_file():
        raise RuntimeError(f"no rerun binary at {exe}")
    return str(exe)


def _die_with_parent() -> None:  # runs in the child between fork and exec (Linux only)
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:
        pass


def web_viewer_url(web_port: int, grpc_url: str) -> str:
    from urllib.parse import quote

    return f"http://{LOOPBACK}:{web_port}/?url={quote(grpc_url, safe='')}"


def start_web_viewer(web_port: int, grpc_url: str) -> tuple[Any, str]:
    """Serve the wheel's web viewer on 127.0.0.1:`web_port` (0: a free one), connected to
    `grpc_url`, from a child process: returns (Popen, the viewer URL)."""
    import subprocess
    import sys

    port = web_port or free_port(LOOPBACK)
    cmd = [rerun_cli_path(), "--serve-web", "--bind", LOOPBACK, "--web-viewer-port", str(port), grpc_url]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL,
                            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
    return proc, web_viewer_url(port, grpc_url)


def stop_web_viewer(proc: Any, timeout_s: float = 3.0) -> None:
    import subprocess

    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=timeout_s)
