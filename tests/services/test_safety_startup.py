"""services.safety startup path (issue 14, recovery): process_age_s, which the ready log line uses
to split a restart into interpreter + imports and the phases after main."""

import subprocess
import sys

from tests.helpers_proc import ROOT, child_env


def test_process_age_counts_from_the_process_start():
    code = ("import time; t = time.monotonic(); from services.safety.service import process_age_s; "
            "time.sleep(0.5); print(process_age_s(), time.monotonic() - t)")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=child_env(), capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    age, since_first_line = (float(v) for v in p.stdout.split())
    # it includes the interpreter's start and the imports, so it is at least the time measured from
    # the first line (clock ticks: 10 ms resolution)
    assert since_first_line - 0.02 <= age < since_first_line + 60.0
    assert age >= 0.5
