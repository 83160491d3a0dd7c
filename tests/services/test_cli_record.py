"""`splatpilot record` names the file a running recorder writes, even between two segments.

The recorder closes a segment by renaming <stem>.rrd to <stem>.part<k>.rrd and then opening
<stem>.rrd afresh; a `record` run in between once listed only the parts (the CLI test caught it
in CI)."""

import json
import os

from services.cli.recording import cmd_record


def test_record_lists_the_live_file_between_segments(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # no runs/ of the checkout's
    log_dir = tmp_path / "up"
    log_dir.mkdir()
    (log_dir / "run.part0001.rrd").write_bytes(b"x" * 1000)  # a closed segment; run.rrd not yet reopened
    state = tmp_path / "up.json"
    state.write_text(json.dumps({"supervisor_pid": os.getpid(), "log_dir": str(log_dir)}))  # a live graph
    assert cmd_record(str(state)) == 0
    out = capsys.readouterr().out
    assert f"{log_dir / 'run.rrd'}  new segment  (being written)" in out, out
    assert f"open it with: rerun {log_dir / 'run.part0001.rrd'} {log_dir / 'run.rrd'}" in out, out
    (log_dir / "run.rrd").write_bytes(b"y" * 2000)  # reopened: listed with its size, once
    assert cmd_record(str(state)) == 0
    out = capsys.readouterr().out
    assert out.count("run.rrd ") == 1 and "0.0 MB  (being written)" in out, out
