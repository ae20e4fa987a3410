"""Load, or on a cold numba cache compile, the control kernels once, before the test workers start.

``tests/conftest.py`` runs this as a script in the pytest-xdist controller: on a fresh install
(CI) the cache is cold and compiling takes tens of CPU seconds (kernel.py's ``cache=True``);
without it every worker, and every ``ncic`` subprocess started meanwhile, would compile the same
kernels at once. The workers wait for the file named on the command line (written when this ends,
also on failure: a broken kernel then fails in the tests that use it, with their message).

    PYTHONPATH=DIR python tests/warm_kernels.py DONE_FILE DIR/ncic

The second argument is the copy of ncic to warm (``tests/conftest.py`` warms each the suite
imports); importing another one is an error, written to DONE_FILE.
"""

from __future__ import annotations

import sys
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: fig21 reaches every kernel a run compiles: the law, the safety filter inside the tick call,
#: the FIR joint and object estimators (numba's cache index lists nothing new after other configs)
CONFIGS = ("config/paper/fig21_moving_object.yaml",)


def warm(pkg: Path) -> None:
    import ncic
    from ncic.config import load_config
    from ncic.runner import Session

    if Path(ncic.__file__).resolve().parent != pkg.resolve():
        raise RuntimeError(f"imported {ncic.__file__}, not the copy in {pkg}")

    for name in CONFIGS:
        cfg, _ = load_config(ROOT / name)
        Session(cfg, progress=False, record=False, fast=True, duration=0.01).run()


if __name__ == "__main__":
    done = Path(sys.argv[1])
    try:
        warm(Path(sys.argv[2]))
        done.write_text("ok\n")
    except BaseException:  # noqa: B036 - the workers must never wait for a file that does not come
        done.write_text(traceback.format_exc())
        raise
