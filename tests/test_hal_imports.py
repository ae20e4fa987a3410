"""The HAL stands on its own: importing any ``hal`` module imports no ``ncic`` module (issue 15,
item 3). Checked in a fresh interpreter, where ``sys.modules`` starts without either package."""

from __future__ import annotations

import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import hal

ROOT = Path(__file__).resolve().parents[1]

_PROBE = """
import importlib, json, pkgutil, sys
import hal
names = sorted(m.name for m in pkgutil.walk_packages(hal.__path__, "hal."))
for name in names:
    importlib.import_module(name)
print(json.dumps({"modules": names, "ncic": sorted(m for m in sys.modules if m == "ncic" or m.startswith("ncic."))}))
"""


def test_no_hal_module_imports_ncic():
    expected = sorted(m.name for m in pkgutil.walk_packages(hal.__path__, "hal."))
    assert {"hal.base", "hal.registry", "hal.errors", "hal.replay", "hal.can.backend", "hal.can.profile",
            "hal.sim.backend", "hal.objects.registry"} <= set(expected)
    done = subprocess.run([sys.executable, "-c", _PROBE], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout.strip().splitlines()[-1])
    assert seen["modules"] == expected  # every module was imported ...
    assert seen["ncic"] == []  # ... and not one ncic module came with them
