"""Section V of the paper reproduced on the simulated DD robot: Figs. 17, 19/20 and 21.

Robust impedance control (eqs. 29–51, ``ncic/robust.py``) on the three-joint direct-drive
robot of Table I with a realistic set-up (docs/paper.md §4.4): viscous friction in the plant but
not in the model, 15 % lighter masses and inertias in the model, 3f3 differentiation at 1 ms,
control at 2.6 ms with the torque held, quantised encoders, torque limits.

* Fig. 17 — step responses for Bo ∈ {20, 100, 200} N s/m, each with and without the robust
  term E_V; metrics: max |X − X_v| (the paper: < 4 mm), steady displacement (analytic
  −0.050 m), overshoot (decreasing with Bo).
* Figs. 19/20 — spheres at joint 2 and the EE, object on the −y side removed at t = 2 s,
  α = 0 and α = 1 (plus α = 1 without joint impedance); metrics: EE motion, posture error at
  the end.
* Fig. 21 — a moving object passing the EE (path in ``config/paper/fig21_moving_object.yaml``);
  metrics: peak force, closest approach, EE displacement, posture change.

    python tools/section5.py --out results/ [--quick]

``run_section5(out_dir, quick)`` is what ``tools/reproduce_paper.py`` calls; progress goes to
stderr, PNGs to ``out_dir``, and the metrics dict is returned (and written as
``section5.json`` when run as a script).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "paper"
BO_VALUES = (20.0, 100.0, 200.0)


@dataclass
class Trace:
    """Time histories at the control ticks of one run (task-space rows x, y)."""

    t: np.ndarray
    X: np.ndarray
    Xd: np.ndarray
    Xv: np.ndarray
    e: np.ndarray
    E_V: np.ndarray
    F: np.ndarray  # (N, k, l) sphere forces
    q: np.ndarray  # measured joint angles
    q_true: np.ndarray  # the plant's joint angles
    obj: np.ndarray  # (N, p, l) object positions as read
    theta_d: np.ndarray
    t_loop: np.ndarray  # every loop tick (1 kHz): time and the torque written to the drives
    tau_loop: np.ndarray
    summary: object = None
    info: dict = field(default_factory=dict)


def simulate(config: str | Path, sets: list[str] = (), duration: float | None = None) -> Trace:
    """Run a config in simulation (fast, no recording) and capture every control tick."""
    from ncic.config import load_config
    from ncic.runner import Session

    cfg, _ = load_config(config, list(sets))
    s = Session(cfg, progress=False, record=False, fast=True, duration=duration)
    ctrl, be = s.controller, s.backend
    rows: dict[str, list] = {k: [] for k in ("t", "X", "Xd", "Xv", "e", "E_V", "F", "q", "q_true", "obj")}
    loop_rows: dict[str, list] = {"t_loop": [], "tau_loop": []}
    l = ctrl.l

    def on_compute(fr):
        """Every loop tick, after the safety stage, before the write (the plant still at fr.t)."""
        loop_rows["t_loop"].append(be.plant.t)
        loop_rows["tau_loop"].append(fr.tau.copy())
        if not fr.recomputed:
            return  # held torque between control ticks: nothing new computed
        out, law = fr.out, ctrl._robust
        rows["t"].append(out.t)
        rows["X"].append(out.X3[:l].copy())
        rows["Xd"].append(out.Xd3[:l].copy())
        if law is not None:
            rows["Xv"].append(law.state.Xv.copy())
            rows["e"].append(law.state.e.copy())
            rows["E_V"].append(law.state.E_V.copy())
        rows["F"].append(out.forces3[:, :l].copy())
        rows["q"].append(fr.q.copy())
        rows["q_true"].append(be.plant.q.copy())
        o = fr.objects
        rows["obj"].append(np.where(o.valid[:, None], o.positions[:, :l], np.nan))

    s.on_compute = on_compute
    summary = s.run()
    if summary.fault:
        raise RuntimeError(f"{config} {sets}: run faulted: {summary.fault}")
    arr = {k: np.asarray(v, dtype=float) for k, v in (rows | loop_rows).items()}
    n = arr["t"].shape[0]
    for k in ("Xv", "e", "E_V"):
        if arr[k].size == 0:
            arr[k] = np.full((n, l), np.nan)
    return Trace(**arr, theta_d=ctrl.ref.theta_d.copy(), summary=summary)


def _log(msg: str) -> None:
    sys.stderr.write(f"[section5] {msg}\n")
    sys.stderr.flush()


# --- Fig. 17 ----------------------------------------------------------------------------------
def fig17_metrics(tr: Trace, steady_analytic: float = -0.05) -> dict:
    """Error max |X − X_v|, steady displacement (mean of the last 0.3 s) and overshoot of the y
    step beyond the analytic steady value −Ko·0.1/(Ke + Ko) = −0.05 m (Fig. 17, docs/paper.md §6.7)."""
    y = tr.X[:, 1] - tr.Xd[:, 1]
    tail = tr.t >= tr.t[-1] - 0.3
    steady = float(np.mean(y[tail]))
    peak = float(np.min(y))
    return {"max_err_mm": 1e3 * float(np.max(np.linalg.norm(tr.e, axis=1))),
            "max_err_y_mm": 1e3 * float(np.max(np.abs(tr.e[:, 1]))),
            "steady_m": steady,
            "overshoot_mm": 1e3 * max(0.0, steady_analytic - peak),
            "peak_force_N": float(np.max(np.linalg.norm(tr.F[:, 0], axis=1)))}


def run_fig17(quick: bool = False) -> tuple[dict, dict]:
    cfg = CONFIG / "fig17_step_Bo.yaml"
    dur = ["loop.duration=3.0"] if quick else []
    traces, table = {}, {}
    for Bo in BO_VALUES:
        for ev in (True, False):
            t0 = time.monotonic()
            tr = simulate(cfg, [f"controller.spheres[0].Bo={Bo}", f"controller.robust.enabled={str(ev).lower()}",
                                *dur])
            traces[(Bo, ev)] = tr
            table[(Bo, ev)] = fig17_metrics(tr)
            _log(f"fig17 Bo={Bo:g} E_V={'on ' if ev else 'off'}: max|X-Xv| {table[(Bo, ev)]['max_err_mm']:.2f} mm, "
                 f"steady {table[(Bo, ev)]['steady_m']:.4f} m ({time.monotonic() - t0:.1f} s)")
    metrics = {f"Bo{int(Bo)}": {"max_err_with_EV_mm": table[(Bo, True)]["max_err_mm"],
                                "max_err_without_EV_mm": table[(Bo, False)]["max_err_mm"],
                                "steady_m": table[(Bo, True)]["steady_m"],
                                "overshoot_mm": table[(Bo, True)]["overshoot_mm"],
                                "peak_force_N": table[(Bo, True)]["peak_force_N"]} for Bo in BO_VALUES}
    metrics["analytic_steady_m"] = -0.05
    return metrics, traces


def plot_fig17(traces: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 1, figsize=(6.5, 6.5), sharex=True)
    for Bo, c in zip(BO_VALUES, ("C0", "C1", "C2")):
        tr = traces[(Bo, True)]
        ax[0].plot(tr.t, tr.X[:, 1] - tr.Xd[:, 1], c, label=f"Bo = {Bo:g} N s/m")
        ax[0].plot(tr.t, tr.Xv[:, 1] - tr.Xd[:, 1], c + ":", lw=1)
        ax[1].plot(tr.t, 1e3 * tr.e[:, 1], c, label=f"Bo = {Bo:g}, with E_V")
        tr0 = traces[(Bo, False)]
        ax[1].plot(tr0.t, 1e3 * tr0.e[:, 1], c + "--", lw=1, label=f"Bo = {Bo:g}, E_V = 0")
    ax[0].axhline(-0.05, color="k", lw=0.5)
    ax[0].set_ylabel("y − y_d [m]  (dotted: X_v)")
    ax[0].set_title("Fig. 17(a): step responses of the end-effector (DD robot, robust control)")
    ax[0].legend(fontsize=8)
    ax[1].set_ylabel("e_y = y − y_v [mm]")
    ax[1].set_xlabel("t [s]")
    ax[1].set_title("Fig. 17(b): error from the ideal trajectory X_v of (29)–(30)")
    ax[1].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- Figs. 19/20 ------------------------------------------------------------------------------
def posture_metrics(tr: Trace) -> dict:
    dq = tr.q_true - tr.theta_d
    dX = np.linalg.norm(tr.X - tr.Xd, axis=1)
    removed = tr.t >= 2.0
    return {"max_ee_disp_mm": 1e3 * float(np.max(dX)),
            "max_joint_disp_rad": float(np.max(np.abs(dq))),
            "joint_disp_at_removal_rad": float(np.max(np.abs(dq[np.searchsorted(tr.t, 2.0) - 1]))),
            "final_joint_err_rad": float(np.max(np.abs(dq[-1]))),
            "final_ee_err_mm": 1e3 * float(dX[-1]),
            "ee_disp_after_removal_mm": 1e3 * float(np.max(dX[removed])) if removed.any() else float("nan")}


def run_fig19_20(quick: bool = False) -> tuple[dict, dict]:
    """α = 0, α = 1 and α = 1 without the joint impedance for the configs' 8 s. ``quick``: each only
    as long as what is judged of it needs — α = 0 its end-effector motion during the push (until
    the object is removed at 2 s: 2.5 s), α = 1 also the posture's return (6 s after the removal:
    the full 8 s), without the joint impedance the self-motion friction stops by 3 s (4 s)."""
    runs = {"alpha0": (CONFIG / "fig19_joint2_alpha0.yaml", [], 2.5),
            "alpha1": (CONFIG / "fig20_joint2_alpha1.yaml", [], None),
            "alpha1_no_joint_impedance": (CONFIG / "fig20_joint2_alpha1.yaml", ["controller.joint.enabled=false"], 4.0)}
    metrics, traces = {}, {}
    for name, (cfg, sets, quick_s) in runs.items():
        t0 = time.monotonic()
        dur = [f"loop.duration={quick_s}"] if quick and quick_s is not None else []
        tr = simulate(cfg, [*sets, *dur])
        traces[name] = tr
        metrics[name] = posture_metrics(tr)
        m = metrics[name]
        _log(f"{name}: max EE {m['max_ee_disp_mm']:.2f} mm, max joint {m['max_joint_disp_rad']:.3f} rad, final joint "
             f"err {m['final_joint_err_rad']:.4f} rad ({time.monotonic() - t0:.1f} s)")
    return metrics, traces


def plot_fig19_20(traces: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [("alpha0", "Fig. 19: α = 0"), ("alpha1", "Fig. 20: α = 1"),
             ("alpha1_no_joint_impedance", "α = 1, no joint impedance")]
    fig, ax = plt.subplots(2, 3, figsize=(12, 6), sharex=True)
    for c, (name, title) in enumerate(names):
        tr = traces[name]
        d = tr.X - tr.Xd
        ax[0, c].plot(tr.t, 1e3 * d[:, 0], label="x")
        ax[0, c].plot(tr.t, 1e3 * d[:, 1], label="y")
        ax[0, c].set_title(f"{title}\n(a) end-effector displacement")
        ax[0, c].set_ylabel("X − X_d [mm]")
        ax[0, c].legend(fontsize=8)
        dq = tr.q_true - tr.theta_d
        for j in range(dq.shape[1]):
            ax[1, c].plot(tr.t, dq[:, j], label=f"joint {j + 1}")
        ax[1, c].set_title("(b) joint displacement")
        ax[1, c].set_ylabel("θ − θ_d [rad]")
        ax[1, c].set_xlabel("t [s]")
        ax[1, c].legend(fontsize=8)
        for a in ax[:, c]:
            a.axvline(2.0, color="k", lw=0.5, ls=":")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- Fig. 21 ----------------------------------------------------------------------------------
def run_fig21(quick: bool = False) -> tuple[dict, Trace]:
    t0 = time.monotonic()
    tr = simulate(CONFIG / "fig21_moving_object.yaml", ["loop.duration=4.0"] if quick else [])
    centre_dist = np.linalg.norm(tr.obj[:, 0] - tr.X, axis=1)
    dq = tr.q_true - tr.theta_d
    m = {"peak_force_N": float(np.max(np.linalg.norm(tr.F[:, 0], axis=1))),
         "min_object_ee_distance_m": float(np.nanmin(centre_dist)),
         "max_ee_disp_mm": 1e3 * float(np.max(np.linalg.norm(tr.X - tr.Xd, axis=1))),
         "max_joint_disp_rad": float(np.max(np.abs(dq))),
         "max_err_mm": 1e3 * float(np.max(np.linalg.norm(tr.e, axis=1))),
         "final_ee_err_mm": 1e3 * float(np.linalg.norm(tr.X[-1] - tr.Xd[-1]))}
    _log(f"fig21: peak F {m['peak_force_N']:.1f} N, closest {m['min_object_ee_distance_m']:.3f} m, max EE "
         f"{m['max_ee_disp_mm']:.1f} mm ({time.monotonic() - t0:.1f} s)")
    return m, tr


def _arm_points(q: np.ndarray) -> np.ndarray:
    """Joint and tip positions of dd3 (Table I lengths, relative angles)."""
    L = (0.25, 0.25, 0.125)
    pts = [np.zeros(2)]
    phi = 0.0
    for qi, li in zip(q, L):
        phi += qi
        pts.append(pts[-1] + li * np.array([np.cos(phi), np.sin(phi)]))
    return np.array(pts)


def plot_fig21(tr: Trace, path: Path, radius: float = 0.2) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 5))
    n = len(tr.t)
    for k in np.linspace(0, n - 1, 9).astype(int):
        p = _arm_points(tr.q_true[k])
        shade = 0.25 + 0.75 * k / (n - 1)
        ax[0].plot(p[:, 0], p[:, 1], "-o", color=(0.2, 0.3, 0.8, shade), ms=3)
        if np.all(np.isfinite(tr.obj[k, 0])):
            ax[0].plot(*tr.obj[k, 0], "o", color=(0.8, 0.1, 0.1, shade), ms=4)
    ax[0].plot(tr.X[:, 0], tr.X[:, 1], "b", lw=1, label="X(t)")
    ax[0].plot(tr.obj[:, 0, 0], tr.obj[:, 0, 1], "r--", lw=1, label="X_o(t)")
    ax[0].add_patch(plt.Circle(tr.Xd[0], radius, fill=False, ls=":", color="gray"))
    ax[0].set_aspect("equal")
    ax[0].set_xlabel("x [m]")
    ax[0].set_ylabel("y [m]")
    ax[0].set_title("Fig. 21: the DD robot avoiding the moving object")
    ax[0].legend(fontsize=8)
    d = tr.X - tr.Xd
    ax[1].plot(tr.t, 1e3 * d[:, 0], label="x − x_d [mm]")
    ax[1].plot(tr.t, 1e3 * d[:, 1], label="y − y_d [mm]")
    ax[1].plot(tr.t, 1e3 * np.linalg.norm(tr.e, axis=1), label="|X − X_v| [mm]")
    ax[1].set_xlabel("t [s]")
    ax[1].legend(fontsize=8)
    ax[1].set_title("end-effector displacement and robust-control error")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- all --------------------------------------------------------------------------------------
def run_section5(out_dir: Path, quick: bool = False) -> dict:
    """Run Figs. 17, 19/20, 21; write fig17.png, fig19_20.png, fig21.png; return the metrics."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    m17, tr17 = run_fig17(quick)
    plot_fig17(tr17, out_dir / "fig17.png")
    m1920, tr1920 = run_fig19_20(quick)
    plot_fig19_20(tr1920, out_dir / "fig19_20.png")
    m21, tr21 = run_fig21(quick)
    plot_fig21(tr21, out_dir / "fig21.png")
    _log(f"done in {time.monotonic() - t0:.1f} s; figures in {out_dir}")
    return {"fig17": m17, "fig19_20": m1920, "fig21": m21,
            "figures": ["fig17.png", "fig19_20.png", "fig21.png"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results", help="output folder for PNGs and section5.json")
    p.add_argument("--quick", action="store_true", help="shorter runs")
    a = p.parse_args(argv)
    metrics = run_section5(Path(a.out), a.quick)
    (Path(a.out) / "section5.json").write_text(json.dumps(metrics, indent=2))
    print(json.dumps(metrics, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
