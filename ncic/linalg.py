"""The small dense solves live in :mod:`hal.linalg` (the simulator and the controller share them)."""

from hal.linalg import solve, spd_inv, spd_solve

__all__ = ["solve", "spd_inv", "spd_solve"]
