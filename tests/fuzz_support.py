"""Shared pieces of the property-based fuzz tests (``tests/test_fuzz_*.py``).

* :func:`call` runs ``ncic.cli.main(argv)`` in-process and returns (exit code, stdout, stderr);
  an exception escaping ``main`` is a failure of the property (it would be a traceback).
* :func:`assert_refused` is the contract for bad input: exit 2 and exactly one stderr line
  ``ncic…: <where>: <what>`` (``where`` a key path, an option or the file).
* :data:`COUNTS` collects the number of generated cases per input kind; the last test of each
  module prints them (and ``NCIC_FUZZ_REPORT=path.json`` writes them, for the README's table).
"""

from __future__ import annotations

import contextlib
import copy
import gc
import io
import json
import math
import os
import re
from collections import Counter
from pathlib import Path

from hypothesis import strategies as st

from ncic.cli import main

COUNTS: Counter[str] = Counter()
OUTCOMES: Counter[str] = Counter()

#: one stderr line: ``ncic: where: what`` (``ncic log info: ...`` for the log tools)
LINE_RE = re.compile(r"^ncic(?: log \w+| replay)?: (?P<where>[^\n]+?): (?P<what>[^\n]+)$")


def call(argv: list[str]) -> tuple[int, str, str]:
    # the heap so far out of a run's full gc pass (as tests/conftest.py does before each test:
    # a hypothesis test makes many calls, and the runs among them each unfreeze it again)
    gc.freeze()
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as e:  # argparse errors exit through SystemExit(2)
            rc = e.code if isinstance(e.code, int) else 1
    return int(rc), out.getvalue(), err.getvalue()


def assert_refused(rc: int, err: str, context: str = "") -> re.Match:
    lines = err.strip().splitlines()
    assert rc == 2, f"{context}: exit {rc}, expected 2; stderr: {err[-2000:]}"
    assert len(lines) == 1, f"{context}: expected one stderr line, got {lines[:5]}"
    assert "Traceback" not in err
    m = LINE_RE.match(lines[0])
    assert m, f"{context}: stderr line does not name where: {lines[0]!r}"
    return m


def report(kind_prefix: str = "") -> dict[str, int]:
    figures = {k: v for k, v in sorted(COUNTS.items()) if k.startswith(kind_prefix)}
    print("\nfuzz cases generated:", json.dumps(figures, indent=1))
    outcomes = {k: v for k, v in sorted(OUTCOMES.items()) if k.startswith(kind_prefix)}
    print("fuzz outcomes:", json.dumps(outcomes, indent=1))
    dest = os.environ.get("NCIC_FUZZ_REPORT")
    if dest:
        p = Path(dest)
        old = json.loads(p.read_text()) if p.is_file() else {}
        old.update({"cases": {**old.get("cases", {}), **figures}, "outcomes": {**old.get("outcomes", {}), **outcomes}})
        p.write_text(json.dumps(old, indent=1, sort_keys=True))
    return figures


# --- hostile values -------------------------------------------------------------------------
SPECIAL_FLOATS = [math.nan, math.inf, -math.inf, -0.0, 0.0, 1e300, -1e300, 1e-300, 5e-324, 1e30, -1e30,
                  1e15, 1e-15, 1.7976931348623157e308]
SPECIAL_INTS = [0, -1, 1, 2**31, 2**63, 2**64, -(2**63), 10**30, 10**400]
SPECIAL_STRINGS = ["", " ", "x", "1e30", ".inf", "nan", "null", "\x00", "a\x00b", "é" * 3, "../../x", "a/b",
                   "{", "[1, 2", "*alias", "&a", "x" * 300]

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.sampled_from(SPECIAL_FLOATS),
    st.sampled_from(SPECIAL_INTS),
    st.sampled_from(SPECIAL_STRINGS),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**20), max_value=10**20),
    st.text(max_size=12),
)


def _nest(x, depth: int):
    for _ in range(depth):
        x = [x]
    return x


structured = st.one_of(
    st.just([]), st.just({}), st.just([[]]), st.just([{}]),
    st.just([[1, 2], [3]]), st.just([[1.0, 2.0], [3.0, math.nan]]), st.just([[1, 0], [0, 1], [0, 0]]),
    st.just([[1, 2, 3]]), st.just([[[1]]]),
    st.integers(2, 70).map(lambda d: _nest(1.0, d)),
    st.sampled_from([300, 3000]).map(lambda n: [1.0] * n),  # long lists (the YAML-size limit: test_fuzz_cli)
    st.lists(st.sampled_from(SPECIAL_FLOATS), min_size=1, max_size=4),
    st.lists(st.lists(st.sampled_from([0.0, 1.0, -1.0, 1e300, math.inf]), min_size=1, max_size=3), min_size=1,
             max_size=3),
)

#: any value a hand-written YAML file could hold at a key, biased towards the nasty ones (a fresh
#: copy each time: a later mutation may write into a drawn list or mapping)
hostile_values = st.one_of(
    scalars,
    structured,
    st.recursive(scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=3),
                 max_leaves=8),
).map(copy.deepcopy)

#: keys the schema does not know, at any level
unknown_keys = st.one_of(st.sampled_from(["zzz", "Me2", "radius_", "kind2", "_x", "spheres ", "nme"]),
                         st.text(min_size=1, max_size=10))
