"""A cold numba cache compiled on two cores: the kernels around the tick in a second process.

The first run after an install compiles every kernel (``cache=True``: later runs load them).
Two thirds of that is the tick itself, one C function (:func:`ncic.kernel.tick_fn_address`); the
rest — the pipeline's whole-tick call, the lean simulated tick and the closed-loop simulator's
stages, the safety filter and check, the world's motion table — calls the tick by address, so it
compiles without it. :func:`start_background` starts a process that compiles, into the same
on-disk cache, the law (the part of the tick that the tick's compile reaches last: it then loads
it) and that rest, while this one compiles the tick; :func:`wait` then lets this process load
what the other wrote instead of compiling it again. The first run takes about the longer of the
two parts, not their sum.

    python -m ncic.precompile     # the second process (compiles, writes the cache, exits)

``NCIC_PRECOMPILE=0`` turns it off; so does a single CPU.
"""

from __future__ import annotations

import atexit
import os
import subprocess
import sys
import time
from pathlib import Path

_helper: subprocess.Popen | None = None


def compile_around_tick() -> None:
    """Load or compile (into the cache) the law that the tick calls last (:func:`ncic.kernel._law`,
    for the types the tick passes: the tick's compile loads it when it gets there), then every
    kernel that calls the tick by address or not at all."""
    import numpy as np
    from numba import typeof, types

    from hal.sim.motion import compile_motion
    from ncic.kernel import _law, compile_tick, safety_check_addr, safety_filter_addr
    from ncic.kernel_loop import compile_tick_loop
    from ncic.sim_kernel import compile_lean

    a1, ints = typeof(np.zeros(1)), typeof(np.zeros(1, dtype=np.int64))
    f, i, b = types.float64, types.int64, types.boolean
    # _law(t, q, v, qdd, ideal, f3, fade, sens, P, I, W, m, l, lp, k) as ncic.kernel._tick_c calls it
    _law.compile((f, a1, a1, a1, b, a1, f, b, a1, ints, a1, i, i, i, i))
    # the signatures SafetyLayer calls them with (contiguous float64, Python ints and bools)
    safety_check_addr.compile((a1, a1, a1, b, i, i))
    safety_filter_addr.compile((a1, a1, a1, i, i, i, i))
    compile_tick()
    compile_tick_loop()
    compile_lean()
    compile_motion()


def start_background() -> bool:
    """Start the second process (once per process; not with one CPU or ``NCIC_PRECOMPILE=0``).
    Returns whether it runs."""
    global _helper
    if _helper is not None:
        return _helper.poll() is None
    if os.environ.get("NCIC_PRECOMPILE", "1") == "0" or (os.cpu_count() or 1) < 2:
        return False
    # the same copies of ncic and hal as this process (numba's cache is per source file), first
    import hal
    import ncic

    roots = list(dict.fromkeys(str(Path(m.__file__).resolve().parents[1]) for m in (ncic, hal)))
    path = os.pathsep.join(roots + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])
    env = {**os.environ, "NCIC_PRECOMPILE": "0", "NCIC_QUIET_COMPILE": "1", "PYTHONPATH": path}
    try:
        _helper = subprocess.Popen([sys.executable, "-m", "ncic.precompile"], env=env, stdin=subprocess.DEVNULL,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    except OSError:  # no second process: this one compiles everything, as without it
        return False
    atexit.register(_stop)
    return True


def wait(timeout: float = 300.0) -> None:
    """Until the second process has ended (at most ``timeout`` s; then it is stopped and this
    process compiles what is left, as it would without it)."""
    if _helper is None or _helper.poll() is not None:
        return
    deadline = time.monotonic() + timeout
    while _helper.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    _stop()


def _stop() -> None:
    if _helper is not None and _helper.poll() is None:
        _helper.kill()
        _helper.wait(5)


if __name__ == "__main__":
    compile_around_tick()
