"""benchmarks.provenance.head_commit in a plain checkout, a git worktree (.git is a file) and a branch whose ref
is only in packed-refs: a run from a worktree recorded "unknown" before."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from benchmarks import provenance


def _git(cwd: Path, *args: str) -> str:
    out = subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=cwd, check=True,
                         capture_output=True, text=True)
    return out.stdout.strip()


def test_head_commit_in_a_worktree(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q", "-b", "main")
    (repo / "f").write_text("x")
    _git(repo, "add", "f")
    _git(repo, "commit", "-q", "-m", "one")
    head = _git(repo, "rev-parse", "HEAD")
    monkeypatch.setattr(provenance, "ROOT", repo)
    assert provenance.head_commit() == head
    _git(repo, "worktree", "add", "-q", "-b", "side", str(tmp_path / "wt"))
    monkeypatch.setattr(provenance, "ROOT", tmp_path / "wt")
    assert (tmp_path / "wt" / ".git").is_file()
    assert provenance.head_commit() == head  # HEAD: ref refs/heads/side, in the main repository's refs
    _git(repo, "pack-refs", "--all")
    assert provenance.head_commit() == head
    _git(tmp_path / "wt", "checkout", "-q", "--detach")
    assert provenance.head_commit() == head
