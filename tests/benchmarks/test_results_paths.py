"""benchmarks.results: where a benchmark writes, and how a run archives the one it replaces."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks import results
from benchmarks.results import EXPERIMENTS, archive_previous, latest, stem_path


def test_paths_of_an_experiment() -> None:
    assert latest("loop") == EXPERIMENTS / "loop" / "latest.json"
    assert latest("loop", quick=True) == EXPERIMENTS / "loop" / "quick" / "latest.json"
    base = EXPERIMENTS / "case23"
    assert stem_path(base, "case23", "case23") == base / "latest.json"
    assert stem_path(base, "case23", "case23_quick", ".md") == base / "quick" / "latest.md"
    assert stem_path(base, "case23", "case23_side_door") == base / "named" / "case23_side_door.json"
    assert stem_path(base, "case23", "/tmp/x/part") == Path("/tmp/x/part.json")


def test_a_run_archives_the_one_it_replaces_once(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(results, "_archived", set())
    out = tmp_path / "loop" / "latest.json"
    out.parent.mkdir(parents=True)
    out.write_text(json.dumps({"commit": "0123456789abcdef+dirty", "rows": [1]}))
    out.with_suffix(".md").write_text("old table")
    dest = archive_previous(out)
    assert dest == tmp_path / "loop" / "archive" / "0123456-dirty.json"
    assert json.loads(dest.read_text())["rows"] == [1] and dest.with_suffix(".md").read_text() == "old table"
    assert not out.exists()
    out.write_text(json.dumps({"commit": "fedcba9876543210", "rows": [2]}))
    assert archive_previous(out) is None and out.exists()  # the run's own rewrite is not archived
    monkeypatch.setattr(results, "_archived", set())  # a new run: the same commit gets -2
    out.write_text(json.dumps({"commit": "0123456789abcdef+dirty", "rows": [3]}))
    assert archive_previous(out) == tmp_path / "loop" / "archive" / "0123456-dirty-2.json"
    assert archive_previous(tmp_path / "named" / "x.json") is None  # only latest.json is archived
