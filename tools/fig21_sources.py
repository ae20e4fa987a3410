"""Where Fig. 21's tracking error comes from: one factor of the realistic set-up changed at a time.

The error is e = X − X_v, the end-effector against the ideal trajectory of the impedance filter
(eqs. 29–30), in the moving-object scenario config/paper/fig21_moving_object.yaml. Each case
re-runs it with one change (model error, camera, control rate, estimators, robust gains, the
object's speed, its virtual inertia) and prints max |e|, so the dominant source is read off the
table (docs/paper.md §6.7b).

    python tools/fig21_sources.py [--out fig21_sources.json] [case ...]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import section5 as s5  # noqa: E402

CFG = s5.CONFIG / "fig21_moving_object.yaml"
EXACT = ["robot.model_error.mass_scale=1", "robot.model_error.inertia_scale=1", "robot.model_error.friction=known"]
IDEAL_CAMERA = ["backend.camera={rate_hz: null, latency_s: 0, noise: 0}", "controller.estimator.objects=exact"]
CASES: dict[str, list[str]] = {
    "baseline": [],
    "exact model (mass, inertia, friction)": EXACT,
    "friction known (15 % mass error kept)": ["robot.model_error.friction=known"],
    "mass exact (friction unmodelled)": ["robot.model_error.mass_scale=1", "robot.model_error.inertia_scale=1"],
    "ideal camera, exact object derivatives": IDEAL_CAMERA,
    "camera latency 0": ["backend.camera.latency_s=0"],
    "camera noise ±3 mm": ["backend.camera.noise=0.003"],
    "control at 1 kHz (not 2.6 ms)": ["controller.rate_hz=1000"],
    "exact joint velocities (no 3f3)": ["backend.measure_velocity=true", "controller.estimator.joints=exact"],
    "Mo = 0 (no object-acceleration term)": ["controller.spheres[0].Mo=0"],
    "object at half speed (period 8 s)": ["objects[0].motion.period=8.0", "loop.duration=8.5"],
    "robust poles −12 (not −6)": ["controller.robust.poles=[-12, -12, -12]"],
    "robust term off (E_V = 0)": ["controller.robust.enabled=false"],
}


def run_case(sets: list[str]) -> dict:
    t0 = time.monotonic()
    tr = s5.simulate(CFG, sets)
    e = np.linalg.norm(tr.e, axis=1)
    return {"max_err_mm": 1e3 * float(e.max()), "t_max_err_s": float(tr.t[int(np.argmax(e))]),
            "max_ee_disp_mm": 1e3 * float(np.max(np.linalg.norm(tr.X - tr.Xd, axis=1))),
            "peak_force_N": float(np.max(np.linalg.norm(tr.F[:, 0], axis=1))), "wall_s": time.monotonic() - t0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", help="case names (default: all)")
    ap.add_argument("--out", type=Path, default=None, help="write the table as JSON")
    args = ap.parse_args(argv)
    names = args.cases or list(CASES)
    res = {}
    print(f"{'case':42s} {'max|X-Xv| mm':>13s} {'at t s':>7s} {'max|X-Xd| mm':>13s} {'peak F N':>9s}")
    for name in names:
        r = res[name] = run_case(CASES[name])
        print(f"{name:42s} {r['max_err_mm']:13.2f} {r['t_max_err_s']:7.3f} {r['max_ee_disp_mm']:13.1f} "
              f"{r['peak_force_N']:9.1f}", flush=True)
    if args.out is not None:
        args.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
