"""Small dense solves without numpy.linalg's per-call overhead (LAPACK through scipy).

For the 2–7 dimensional systems of one control tick, ``np.linalg.solve`` spends most of its
≈5 µs in Python-level type checks; calling LAPACK directly costs ≈1 µs. Same results.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack

_dposv = lapack.dposv
_dgesv = lapack.dgesv


def spd_solve(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """X = A⁻¹B for symmetric positive-definite A (Cholesky, LAPACK dposv)."""
    _, x, info = _dposv(A, B)
    if info != 0:
        raise np.linalg.LinAlgError(f"matrix not positive definite (dposv info {info})")
    return x


def spd_inv(A: np.ndarray) -> np.ndarray:
    """A⁻¹ for symmetric positive-definite A."""
    return spd_solve(A, np.eye(A.shape[0]))


def solve(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """X = A⁻¹B for a general square A (LU, LAPACK dgesv)."""
    _, _, x, info = _dgesv(A, B)
    if info != 0:
        raise np.linalg.LinAlgError(f"singular matrix (dgesv info {info})")
    return x
