"""Names that explain themselves (issue 15, item 4): outside the equation modules no local or
argument has a two-letter name, except the symbols of the paper and of the protocols, and a
few conventions every reader knows.

The equation modules (the ones ``pyproject.toml`` lets keep the paper's upper-case symbols) are
exempt: there ``Mx``, ``Jc`` or ``lp`` *are* the equation's names. Elsewhere a two-letter name
must be on the list below, each with the reason it reads well.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: the modules that compute equations (same set as pyproject's per-file N803/N806 ignores)
EQUATION_MODULES = re.compile(
    r"ncic/(kernel|kernel_loop|sim_kernel|impedance|virtual|law|robust|design|filters|stability|linalg|model|"
    r"closed_loop|controller|safety|reach|resolve|frames)\.py|"
    r"hal/(linalg|sim/dynamics|sim/environment|sim/motion|can/simworld|objects/config|objects/vision|objects/sender)\.py")

ALLOWED = {
    # the paper's symbols (impedances of eqs. 2, 7, 10; X0/X1 the quintic's ends, Xd eq. 2's X_d)
    "Me", "Be", "Ke", "Mj", "Bj", "Kj", "Mo", "Bo", "Ko", "Mw", "Bw", "Kw", "X0", "X1", "Xd", "dq", "dp", "dt",
    # RK4's stage values (k1..k4 of q, v, a) and a plant's initial state
    "q2", "q3", "q4", "v2", "v3", "v4", "a1", "a2", "a3", "a4", "q0", "v0", "t0",
    # CiA 402 control/status words and object dictionary, the MIT protocol's gains and targets
    "cw", "sw", "SW", "od", "kp", "kd", "pd", "vd",
    # a unit vector's components, a row's first values
    "ux", "uy", "uz", "a0", "c0", "f0", "p0",
    # conventions: ok, fn, a file descriptor, bounds, stamps in ns / s, µs, matplotlib axes / grid spec,
    # numpy's float64 code, the gc module's config key, config keys `at` / `to` (documented names)
    "ok", "fn", "fd", "lo", "hi", "ns", "ts", "us", "ax", "gs", "f8", "gc", "at", "to",
}


def _names(tree: ast.AST):
    for n in ast.walk(tree):
        if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store):
            yield n.id, n.lineno
        elif isinstance(n, ast.arg):
            yield n.arg, n.lineno


def test_no_unexplained_two_letter_names_outside_the_equations():
    bad = []
    files = sorted((ROOT / "ncic").rglob("*.py")) + sorted((ROOT / "hal").rglob("*.py"))
    assert len(files) > 50  # the whole library is scanned
    for f in files:
        rel = f.relative_to(ROOT).as_posix()
        if EQUATION_MODULES.fullmatch(rel):
            continue
        for name, line in _names(ast.parse(f.read_text(encoding="utf-8"))):
            if len(name) == 2 and not name.startswith("_") and name not in ALLOWED:
                bad.append(f"{rel}:{line}: {name}")
    assert not bad, "two-letter names outside the equations (name them for what they hold):\n" + "\n".join(bad)


def test_the_equation_modules_are_the_ones_pyproject_exempts():
    text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    for part in ("kernel,kernel_loop,sim_kernel,impedance,virtual,law,robust,design,filters,stability,linalg,model,"
                 "closed_loop,controller,safety,reach,resolve,frames",
                 "linalg,sim/dynamics,sim/environment,sim/motion,can/simworld,objects/config,objects/vision,objects/sender"):
        assert part in text
