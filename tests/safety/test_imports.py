"""shared.safety is importable without torch and zenoh (a controller on a small computer)."""

import subprocess
import sys

from tests.helpers_proc import ROOT


def test_importing_shared_safety_loads_neither_torch_nor_zenoh() -> None:
    code = (
        "import sys, importlib, pkgutil, shared.safety as s\n"
        "for m in pkgutil.iter_modules(s.__path__):\n"
        "    importlib.import_module('shared.safety.' + m.name)\n"
        "bad = [m for m in ('torch', 'zenoh') if m in sys.modules]\n"
        "print(bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, f"shared.safety loaded {r.stdout.strip()} ({r.stderr[-500:]})"
