"""Suite-wide set-up for parallel runs (pytest-xdist: the README's ``pytest -q -n 2``).

* The numba kernels are loaded, or on a cold cache (a fresh install: CI) compiled, once, by
  ``tests/warm_kernels.py`` started from the xdist controller while the workers start and
  collect; a worker runs its first test only when that is done. Otherwise each worker, and
  each ``ncic`` subprocess a test starts meanwhile, compiles the same kernels at once (tens of
  CPU seconds each on two cores). Without xdist nothing changes: the first test compiles.
* ``-n`` without ``--dist`` means ``--dist loadfile`` here: a file's tests stay in one worker (its
  module fixtures run once: the Section V and Fig. 11 scenarios, the Dask cluster, the benchmark
  run), and the files are handed out in the order collected, with the longest first (not xdist's
  reorder by test count), so that neither worker ends the run alone on a long file. Set here,
  not in pyproject's addopts, so that a venv without pytest-xdist still runs ``pytest``.
* Before each test the objects the worker holds so far (imports, module fixtures, earlier
  tests: ~150 000 after a few files) go to gc's permanent generation (``gc.freeze()``, O(1)), so
  that a run's full gc pass before the drives are enabled (``loop.gc: freeze``, the default)
  scans what the test made, as in an ``ncic run`` process, not the whole suite's heap (80–140 ms
  per run in a loaded worker). The loop's ``gc.unfreeze()`` at the end of a run releases them
  again, so nothing stays uncollectable.
* Bytecode caching is on for the suite's own processes, whatever ``PYTHONDONTWRITEBYTECODE``
  says: the suite starts ~150 Python processes (xdist workers, ``ncic`` and tool subprocesses,
  writer processes, Dask workers), and with the variable set each of them compiles every module
  it imports from source again — 20 s of the suite's wall time on this 2-core machine (160 s
  against 180 s). Where the tree cannot be written Python skips the cache silently.
"""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

os.environ.pop("PYTHONDONTWRITEBYTECODE", None)  # (module doc; inherited by every process started from here)
sys.dont_write_bytecode = False

_READY = "NCIC_TEST_KERNELS_READY"  # the files tests/warm_kernels.py writes when it has ended
_WAIT_S = 900.0  # a cold compile on a loaded 2-core machine is ~1.5 min; far beyond that: go on

#: the longest files (measured with -n 2, ``--durations``), handed out first; the rest keep their order
LONGEST_FIRST = ("test_sweep.py", "test_fuzz_configs.py", "test_live.py", "test_section5.py", "test_kernel.py",
                 "test_record.py", "test_pipeline.py", "test_fuzz_logs.py", "test_panda.py", "test_replay.py",
                 "test_log_roundtrip.py", "test_objects_udp.py", "test_paper_section4.py", "test_daemon.py")


@pytest.fixture(autouse=True)
def _gc_frozen_before_each_test():
    """The heap the worker holds before this test: out of the run's gc pass (module doc)."""
    gc.freeze()
    yield


def _is_xdist_controller(config: pytest.Config) -> bool:
    return bool(getattr(config.option, "numprocesses", None)) and not hasattr(config, "workerinput")


def _ncic_copies() -> list[Path]:
    """The ncic package directories the run imports, each with its own numba cache: the one on
    this sys.path (the workers', with the working directory first under ``python -m pytest``) and
    the installed one that scripts and the ``ncic`` console script import. They differ after a
    non-editable install (CI): without warming both, the suite compiles the kernels twice."""
    from importlib.machinery import PathFinder

    here = {"", os.getcwd()}
    out: list[Path] = []
    for path in (sys.path, [p for p in sys.path if p not in here]):
        spec = PathFinder.find_spec("ncic", path)
        if spec is not None and spec.submodule_search_locations:
            d = Path(next(iter(spec.submodule_search_locations))).resolve()
            if d not in out:
                out.append(d)
    return out


def pytest_configure(config: pytest.Config) -> None:
    if not _is_xdist_controller(config):
        return
    if config.option.dist == "load":  # xdist's default for -n (an explicit --dist other than load stays)
        config.option.dist = "loadfile"
    config.option.loadscopereorder = False
    tmp = Path(tempfile.mkdtemp(prefix="ncic_kernels_"))
    script = Path(__file__).with_name("warm_kernels.py")
    done, config._ncic_warm = [], []
    for i, pkg in enumerate(_ncic_copies()):  # in parallel: two copies, two cores
        done.append(str(tmp / f"done{i}"))
        path = [str(pkg.parent), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
        config._ncic_warm.append(subprocess.Popen([sys.executable, str(script), done[-1], str(pkg)], env=env,
                                                  cwd=script.parents[1]))
    os.environ[_READY] = os.pathsep.join(done)  # inherited by the workers xdist starts after this hook


def pytest_unconfigure(config: pytest.Config) -> None:
    for proc in getattr(config, "_ncic_warm", ()):
        if proc.poll() is None:  # the run ended (or was interrupted) first
            proc.kill()
            proc.wait(10)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if not hasattr(config, "workerinput"):  # a plain run keeps pytest's order
        return
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    # sorted() is stable: within a file, and among the other files, the collection order stays
    items[:] = sorted(items, key=lambda it: rank.get(it.path.name, len(rank)))


def pytest_collection_finish(session: pytest.Session) -> None:
    ready = os.environ.get(_READY)
    if not ready or not hasattr(session.config, "workerinput"):
        return
    deadline = time.monotonic() + _WAIT_S
    while not all(os.path.exists(f) for f in ready.split(os.pathsep)) and time.monotonic() < deadline:
        time.sleep(0.1)
