"""shared.osutil.clear_stale_numba_cache: numba's disk cache is keyed on the kernel file alone, so an edit of a
module the kernel compiles in is not seen (the control shows numba's behaviour); the guarded kernel sees it.
Each step runs in a fresh interpreter, as a service restart would."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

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


def _call(tmp: Path, module: str, cache_dir: Path | None) -> int:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = str(cache_dir)
    env["PYTHONPATH"] = os.pathsep.join([str(tmp), str(ROOT)])
    out = subprocess.run([sys.executable, "-c", f"from kpkg.{module} import g; print(g())"], env=env, cwd=tmp,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return int(out.stdout.strip())


@pytest.mark.parametrize("where", ["in_tree", "NUMBA_CACHE_DIR"])
def test_an_edit_of_a_compiled_in_module_is_seen(tmp_path: Path, where: str) -> None:
    user = tmp_path / "numba_cache" if where == "NUMBA_CACHE_DIR" else None
    pkg = tmp_path / "kpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "plain.py").write_text(KERNEL.format(guard=""))
    (pkg / "guarded.py").write_text(KERNEL.format(guard=GUARD))
    _helper(pkg, 1)
    assert _call(tmp_path, "plain", user) == 1 and _call(tmp_path, "guarded", user) == 1
    # numba's folder for kpkg: the in-tree __pycache__, or under NUMBA_CACHE_DIR "<dir name>_<sha1 of its path>"
    cache = pkg / "__pycache__" if user is None else next(user.glob("kpkg_*"))
    assert list(cache.glob("guarded.*.nbi")) and (cache / "guarded.deps").is_file()
    _helper(pkg, 2)  # the kernels' own files are untouched
    assert _call(tmp_path, "plain", user) == 1  # numba: the stale machine code
    assert _call(tmp_path, "guarded", user) == 2
    index = next(cache.glob("guarded.*.nbi"))
    stamp = index.stat().st_mtime_ns
    assert _call(tmp_path, "guarded", user) == 2
    assert index.stat().st_mtime_ns == stamp  # loaded from the cache: the matching stamp cleared nothing


def test_every_cached_kernel_module_that_imports_the_project_is_guarded() -> None:
    """CONTRIBUTING's rule: a module with cache=True kernels that imports from shared/ (whose njit functions or
    constants it may compile in) calls clear_stale_numba_cache after its imports."""
    missing = []
    for f in sorted((ROOT / "shared").rglob("*.py")):
        text = f.read_text()
        if "cache=True" in text and "\nfrom shared." in text and f.name != "osutil.py":
            if "clear_stale_numba_cache(__file__" not in text:
                missing.append(str(f.relative_to(ROOT)))
    assert not missing, f"cached numba modules without the guard: {missing}"
