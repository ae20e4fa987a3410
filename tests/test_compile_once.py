"""Every compiled kernel is compiled once: one machine code per numba function.

A second specialisation of a kernel (numba compiles one per distinct argument types, and a call
from compiled code with a constant argument types it as a literal) costs a cold start seconds:
``cl_stage`` called with constants used to be compiled three times (≈ 5 s of the first run's
≈ 40 s). The runs below reach every kernel a run uses (ideal and measured mode, the lean simulated
tick and the closed-loop simulator, the NCIC and the robust law, the FIR estimators, the safety
filter); then each kernel called from Python holds one signature, and the kernels that compiled
code calls with constants are closed to compiling (their one signature serves those calls).

(A warm cache loads only the kernels Python calls: the callees' code is inside theirs, so
their dispatchers show no signature here; numba's on-disk index lists every kernel it saved:
the second test reads it.)
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

_CHILD = r"""
import gc, json
from numba.core.registry import CPUDispatcher
from ncic.config import load_config
from ncic.runner import Session
for path in ("config/demo.yaml", "config/paper/fig21_moving_object.yaml", "config/paper/fig17_step_Bo.yaml"):
    cfg, _ = load_config(path)
    summary = Session(cfg, progress=False, record=False, fast=True, duration=0.05).run()
    assert summary.fault is None, summary.fault
out = {}
for d in gc.get_objects():
    if isinstance(d, CPUDispatcher) and d.py_func.__module__.startswith(("ncic", "hal")):
        out[d.py_func.__module__ + "." + d.py_func.__name__] = [[str(s) for s in d.signatures], d._can_compile]
print("SIGS " + json.dumps(out))
"""


def test_each_kernel_has_one_signature():
    p = subprocess.run([sys.executable, "-c", _CHILD], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    sigs = json.loads(next(ln for ln in p.stdout.splitlines() if ln.startswith("SIGS "))[5:])
    # the runs reached the kernels that matter (else the check below would pass on nothing)
    for name in ("ncic.kernel.tick", "ncic.kernel_loop.tick_loop", "ncic.kernel_loop.tick_pre",
                 "ncic.sim_kernel.cl_tick", "ncic.sim_kernel.cl_stage", "ncic.sim_kernel.cl_law_stage",
                 "ncic.sim_kernel.cl_begin", "ncic.kernel.safety_filter_addr"):
        assert sigs.get(name, [[]])[0], (name, sorted(sigs))
    several = {name: s for name, (s, _open) in sigs.items() if len(s) > 1}
    assert not several, several
    # cl_tick calls cl_stage with (0, SRC_FIRST, ...), cl_law_stage with False: literals
    for name in ("ncic.sim_kernel.cl_stage", "ncic.sim_kernel.cl_begin", "ncic.sim_kernel.cl_tick",
                 "ncic.kernel_loop.tick_loop"):
        assert sigs[name][1] is False, f"{name} may still compile another specialisation"


_INDEX = r"""
import gc, json
import ncic.kernel, ncic.kernel_loop, ncic.sim_kernel, hal.sim.motion
from numba.core.registry import CPUDispatcher
ncic.kernel.tick_fn_address()  # (the tick's cfunc: its cache object)
out = {}
for d in [o for o in gc.get_objects() if isinstance(o, CPUDispatcher)] + [ncic.kernel._tick_cfunc]:
    f = getattr(d, "py_func", None) or d.__wrapped__
    if f.__module__.startswith(("ncic", "hal")):
        index = d._cache._cache_file._load_index()  # {} unless saved for this very source (numba checks its stamp)
        out[f.__module__ + "." + f.__name__] = [str(key[0]) for key in index]
print("INDEX " + json.dumps(out))
"""


def test_the_cache_holds_one_machine_code_per_kernel():
    """What numba's on-disk cache holds for the current source of each kernel: at most one
    signature. A second one is a kernel compiled again for other argument types — literal
    constants, or the second process of a cold start (ncic.precompile) compiling the law for
    other types than the tick passes, so that the tick compiles it once more. Run after that
    second process has run here (it loads or compiles its kernels), and after whatever this
    suite, or any run since the source changed, compiled into this cache."""
    p = subprocess.run([sys.executable, "-m", "ncic.precompile"], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    p = subprocess.run([sys.executable, "-c", _INDEX], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    index = json.loads(next(ln for ln in p.stdout.splitlines() if ln.startswith("INDEX "))[6:])
    for name in ("ncic.kernel._law", "ncic.kernel._tick_c", "ncic.sim_kernel.cl_stage", "ncic.kernel_loop.tick_loop"):
        assert index.get(name), (name, "not in the cache")  # (compiled by the runs and the second process)
    several = {name: sigs for name, sigs in index.items() if len(sigs) > 1}
    assert not several, several
