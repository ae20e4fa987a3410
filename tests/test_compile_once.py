"""Every compiled kernel is compiled once: one machine code per numba function.

A second specialisation of a kernel (numba compiles one per distinct argument types, and a call
from compiled code with a constant argument types it as a literal) costs a cold start seconds:
``cl_stage`` called with constants used to be compiled three times (≈ 5 s of the first run's
≈ 40 s). The runs below reach every kernel a run uses (ideal and measured mode, the lean simulated
tick and the closed-loop simulator, the NCIC and the robust law, the FIR estimators, the safety
filter); then each kernel called from Python holds one signature, and the kernels that compiled
code calls with constants are closed to compiling (their one signature serves those calls).

(A warm cache loads only the kernels Python calls: the callees' code is inside theirs, so
their dispatchers show no signature here; a cold compile, which would list them, takes ~40 s.)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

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


_COLD = r"""
import json, sys
from numba.core import event
compiled = []
class _L(event.Listener):
    def on_start(self, ev):
        pass
    def on_end(self, ev):
        f = ev.data["dispatcher"].py_func
        compiled.append(f.__module__ + "." + f.__name__)
event.register("numba:compile", _L())
from ncic.cli import main
rc = main(["run", "config/demo.yaml", "--duration", "0.01", "--no-record", "--quiet", "--fast"])
print("COMPILED " + json.dumps(compiled))
sys.exit(rc)
"""


@pytest.mark.slow
def test_cold_cache_compiles_the_law_and_the_rest_in_a_second_process(tmp_path):
    """An empty numba cache (a fresh install): the run says once that it compiles, compiles the
    tick, and loads the law and the kernels around the tick that the second process
    (ncic.precompile) compiled meanwhile into the same cache, instead of compiling them again."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    env.pop("NCIC_QUIET_COMPILE", None)
    env.pop("NCIC_PRECOMPILE", None)
    p = subprocess.run([sys.executable, "-c", _COLD], cwd=ROOT, capture_output=True, text=True, timeout=600,
                       env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stderr.count("ncic: compiling the control kernels") == 1, p.stderr[-2000:]
    main_compiled = set(json.loads(next(ln for ln in p.stdout.splitlines() if ln.startswith("COMPILED "))[9:]))
    assert "ncic.kernel._forces" in main_compiled  # (this process did compile the tick)
    for name in ("ncic.kernel._law", "ncic.kernel._sensitivities", "ncic.sim_kernel.cl_stage",
                 "ncic.sim_kernel.cl_tick", "ncic.kernel_loop.tick_loop", "ncic.kernel.safety_filter"):
        assert name not in main_compiled, (name, sorted(main_compiled))
    cached = {f.name.split("-")[0] for f in (tmp_path / "cache").rglob("*.nbi")}
    assert {"kernel._law", "kernel._tick_c", "sim_kernel.cl_tick", "kernel_loop.tick_loop"} <= cached, cached
