"""shared.osutil.clear_stale_numba_cache: numba's disk cache is keyed on the kernel file alone, so an edit of a
module the kernel compiles in is not seen (the control shows numba's behaviour); the guarded kernel sees it.
Each step runs in a fresh interpreter, as a service restart would."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

KERNEL = """
import numba
import kpkg.helper
from kpkg.helper import f
{guard}

@numba.njit(cache=True)
def g():
    return f()
"""
GUARD = ("from shared.osutil import clear_stale_numba_cache\n"
         "clear_stale_numba_cache(__file__, ('kpkg.helper',))")


def _helper(pkg: Path, value: int) -> None:
    (pkg / "helper.py").write_text(f"import numba\n\n\n@numba.njit(cache=True)\ndef f():\n    return {value}\n")


def _call(tmp: Path, module: str) -> int:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["PYTHONPATH"] = os.pathsep.join([str(tmp), str(ROOT)])
    out = subprocess.run([sys.executable, "-c", f"from kpkg.{module} import g; print(g())"], env=env, cwd=tmp,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return int(out.stdout.strip())


def test_an_edit_of_a_compiled_in_module_is_seen(tmp_path: Path) -> None:
    pkg = tmp_path / "kpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "plain.py").write_text(KERNEL.format(guard=""))
    (pkg / "guarded.py").write_text(KERNEL.format(guard=GUARD))
    _helper(pkg, 1)
    assert _call(tmp_path, "plain") == 1 and _call(tmp_path, "guarded") == 1
    cache = pkg / "__pycache__"
    assert list(cache.glob("guarded.*.nbi")) and (cache / "guarded.deps").is_file()
    _helper(pkg, 2)  # the kernels' own files are untouched
    assert _call(tmp_path, "plain") == 1  # numba: the stale machine code
    assert _call(tmp_path, "guarded") == 2
    assert _call(tmp_path, "guarded") == 2  # and cached again (the stamp matches now)
