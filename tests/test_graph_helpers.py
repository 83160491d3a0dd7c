"""tests.graph_helpers.startup_report: a graph that does not come up names the services it never saw alive
and shows their logs' tails, so that a timeout can be read from CI's output alone."""

from pathlib import Path

from tests.graph_helpers import startup_report

OUT = """2026-12-25 01:34:29,215 INFO supervisor: started router pid=1 (start #1)
2026-12-25 01:34:29,389 INFO supervisor: started safety pid=2 (start #1)
2026-12-25 01:34:29,390 INFO supervisor: started planner pid=3 (start #1)
2026-12-25 01:34:30,409 INFO supervisor: router alive after 1.25 s (pid=1)
2026-12-25 01:34:31,409 INFO supervisor: planner alive after 2.00 s (pid=3)
"""


def test_the_report_names_the_services_never_alive_with_their_logs(tmp_path: Path) -> None:
    (tmp_path / "safety.log").write_text("".join(f"line {i}\n" for i in range(100)) + "compiling kernels\n")
    (tmp_path / "planner.log").write_text("planner ready\n")
    report = startup_report(OUT, tmp_path)
    assert "never alive: ['safety']" in report
    assert "--- safety.log (tail)" in report and "compiling kernels" in report
    assert "line 10\n" not in report  # only the tail
    assert "planner.log" not in report  # it came up
    assert "router alive after 1.25 s" in report


def test_a_service_without_a_log_is_still_named(tmp_path: Path) -> None:
    report = startup_report(OUT.replace("planner alive", "x"), tmp_path)
    assert "never alive: ['planner', 'safety']" in report and report.count("(no log)") == 2
