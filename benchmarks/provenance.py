"""Where a benchmark ran: the machine, and the code's commit as it was when the run STARTED.

`RUN_COMMIT` is read once, on import (at the start of a run), so a commit made while a long
run is going does not relabel its results. "+dirty" marks tracked files changed since that
commit (the code that ran is then not exactly the commit).
"""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.node()} {cpu}, {os.cpu_count()} cpu, python {platform.python_version()}"


def head_commit() -> str:
    """HEAD's commit, read from .git (works without a git binary); "unknown" outside a checkout."""
    git = ROOT / ".git"
    try:
        if git.is_file():  # a worktree: .git says where its HEAD is, and commondir where the refs are
            git = (ROOT / git.read_text().strip().removeprefix("gitdir:").strip()).resolve()
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head
        ref = head[5:]
        common = (git / (git / "commondir").read_text().strip()).resolve() if (git / "commondir").exists() else git
        if (common / ref).exists():
            return (common / ref).read_text().strip()
        for line in (common / "packed-refs").read_text().splitlines():
            if line.endswith(" " + ref):
                return line.split()[0]
    except OSError:
        pass
    return "unknown"


def _dirty() -> bool:
    try:
        out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":!docs"],
                             cwd=ROOT, capture_output=True, text=True, timeout=10)
        return out.returncode == 0 and bool(out.stdout.strip())
    except (OSError, subprocess.SubprocessError):
        return False


RUN_COMMIT = head_commit() + ("+dirty" if _dirty() else "")


def loadavg() -> str:
    """/proc/loadavg as it reads (a benchmark records it before and after its run), "n/a" where there is none."""
    try:
        return Path("/proc/loadavg").read_text().strip()
    except OSError:
        return "n/a"
