#!/usr/bin/env python3
"""Reproduce the paper's simulations (Section IV) and experiments (Section V, simulated).

    python tools/reproduce_paper.py [--out results/] [--quick] [--workers N] [--scheduler tcp://HOST:PORT]
                                    [--section 4|5|all]

Runs every scenario in ``config/paper/`` with the ``--set`` sweeps of its figure, writes PNG
figures laid out like the paper's, and ``results.md`` + ``results.json``: each figure's
metrics and, where docs/paper.md §6 gives a closed form, the measured deviation from it with
its tolerance and a pass/fail verdict.

The simulations run on the engine of ``ncic sweep`` (:mod:`ncic.sweep.engine`, Dask
distributed): an embedded LocalCluster of ``--workers`` processes (default one per core), or
the cluster at ``--scheduler`` (its workers need this repository at the same path: they read
the configs from it). Section V's three figures are three tasks among Section IV's runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
CFG = ROOT / "config" / "paper"
X0 = np.array([(1 + np.sqrt(2)) / 5, 0.2])

# (key, config, --set list, duration) — every run of Section IV
SWEEPS: dict[str, tuple[str, list[str], float | None]] = {}
SWEEPS["fig4"] = ("fig04_contact_conventional.yaml", [], None)
for Ko in (100, 200, 300):
    SWEEPS[f"fig5_Ko{Ko}"] = ("fig05_contact_ncic_Ko.yaml", [f"controller.spheres[0].Ko={Ko}"], None)
    SWEEPS[f"fig5_r0.1_Ko{Ko}"] = ("fig05_contact_ncic_Ko.yaml", [f"controller.spheres[0].Ko={Ko}",
                                                                  "controller.spheres[0].radius=0.1"], None)
for Bo in (10, 50, 90):
    SWEEPS[f"fig6_Bo{Bo}"] = ("fig06_contact_ncic_Bo.yaml", [f"controller.spheres[0].Bo={Bo}"], None)
    SWEEPS[f"fig6_r0.1_Bo{Bo}"] = ("fig06_contact_ncic_Bo.yaml", [f"controller.spheres[0].Bo={Bo}",
                                                                  "controller.spheres[0].radius=0.1"], None)
for Ko in (0, 50, 100):
    SWEEPS[f"fig8_Ko{Ko}"] = ("fig08_moving_object.yaml", [f"controller.spheres[0].Ko={Ko}"], None)
for phi in (0, 45, 90):
    SWEEPS[f"fig9_phi{phi}"] = ("fig09_step_rotation.yaml", [f"controller.spheres[0].rotation_deg={phi}"], 3.0)
SWEEPS["eq19_sine"] = ("fig09_step_rotation.yaml", [
    "objects[0].position=null",
    "objects[0].motion={kind: cosine, center: [0.6328427124746190, 0.2, 0], amplitude: [0.05, 0, 0], "
    "period: 0.5, phase_deg: -90}"], 3.0)
SWEEPS["outside"] = ("fig11a_alpha1.yaml", ["objects[0].motion.start=[-0.25, 0.75, 0]"], 1.0)
SWEEPS["fig11a"] = ("fig11a_alpha1.yaml", [], None)
SWEEPS["fig11b"] = ("fig11b_alpha0.yaml", [], None)
for M in (0.5, 1.0, 1.5):
    SWEEPS[f"fig13_M{M}"] = ("fig13_variable_inertia.yaml", [f"controller.spheres[0].design.M_max={M}"], None)
    SWEEPS[f"fig13_1d_M{M}"] = ("fig13_variable_inertia.yaml", [
        f"controller.spheres[0].design.M_max={M}",
        "objects[0].motion={kind: cosine, center: [0.7328427124746190, 0.2, 0], amplitude: [0.15, 0, 0], "
        "period: 2.0, until: 2.0}"], 3.5)
QUICK = {"fig4", "fig5_r0.1_Ko100", "fig9_phi0", "eq19_sine", "outside", "fig11a", "fig11b", "fig13_1d_M1.5"}


def _run(key: str) -> tuple[str, dict, float]:
    from ncic.trace import simulate

    cfg, sets, duration = SWEEPS[key]
    t0 = time.monotonic()
    tr, summary, _ = simulate(CFG / cfg, sets, duration=duration)
    keep = {k: getattr(tr, k) for k in ("t", "q", "X", "Xd", "Xdot", "F", "active", "f_ext", "objects", "Mo")}
    keep["exit_code"] = summary.exit_code
    return key, keep, time.monotonic() - t0


def _run_section5_figure(name: str, quick: bool):
    """One of Section V's figures (tools/section5.py) as one task: ``(metrics, traces)``."""
    sys.path.insert(0, str(ROOT / "tools"))
    import section5

    return {"fig17": section5.run_fig17, "fig19_20": section5.run_fig19_20, "fig21": section5.run_fig21}[name](quick)


def run_all(keys: list[str], workers: int | None = None, scheduler: str | None = None,
            section5: tuple[str, ...] = (), quick: bool = False) -> tuple[dict[str, dict], dict[str, tuple]]:
    """Section IV's runs ``keys`` and Section V's figures ``section5`` on the sweep engine."""
    from ncic.sweep.engine import open_client, run_tasks

    if __name__ != "__main__":  # imported (not run as a script): ship this module's functions by value
        import cloudpickle

        cloudpickle.register_pickle_by_value(sys.modules[__name__])
    out: dict[str, dict] = {}
    s5: dict[str, tuple] = {}
    # Section V's figures first: each is several runs, the longest tasks
    jobs = [(f"section5-{name}", (_run_section5_figure, name, quick)) for name in section5]
    jobs += [(f"section4-{key}", (_run, key)) for key in keys]
    n = len(jobs)
    t0 = time.monotonic()
    with open_client(workers, scheduler) as client:
        print(f"  on {scheduler or 'a LocalCluster'} with {len(client.scheduler_info()['workers'])} workers",
              file=sys.stderr)
        for i, (job, res, err) in enumerate(run_tasks(client, _call, jobs), 1):
            if err is not None:
                raise RuntimeError(f"{job}: {type(err).__name__}: {err}") from err
            if job.startswith("section5-"):
                s5[job.removeprefix("section5-")] = res
                print(f"[{i:2d}/{n}] Section V {job.removeprefix('section5-'):<8} "
                      f"(elapsed {time.monotonic() - t0:5.1f} s)", file=sys.stderr, flush=True)
                continue
            key, tr, wall = res
            out[key] = tr
            print(f"[{i:2d}/{n}] {key:<18} {tr['t'][-1] + 1e-3:5.2f} s simulated in {wall:5.1f} s "
                  f"(elapsed {time.monotonic() - t0:5.1f} s)", file=sys.stderr, flush=True)
    return {k: out[k] for k in keys}, s5


def _call(fn, *args):
    return fn(*args)


# --- metrics ---------------------------------------------------------------------------------
def check(name: str, value: float, tol: float, ref: str) -> dict:
    return {"check": name, "deviation": float(value), "tolerance": tol, "pass": bool(abs(value) <= tol),
            "reference": ref}


def contact_metrics(tr: dict) -> dict:
    fy = tr["f_ext"][:, 1]
    hit = np.flatnonzero(fy > 0)
    return {"peak_force_N": float(fy.max()), "steady_force_N": float(fy[-1]),
            "impact_speed_mps": float(abs(tr["Xdot"][hit[0], 1])) if hit.size else 0.0,
            "contact": bool(hit.size)}


def ncic_steady_force(Ko: float, r: float, Ke: float = 100.0, Kw: float = 1e4) -> float:
    """Ke(y + 0.2) = Kw(−y) + Ko(r − y) (docs/paper.md §6.5)."""
    y = (Ko * r - 0.2 * Ke) / (Ke + Kw + Ko)
    return -Kw * y if y < 0 else 0.0


def fig9_equilibrium(phi_deg: float) -> np.ndarray:
    from scipy.optimize import fsolve

    c, s = np.cos(np.radians(phi_deg)), np.sin(np.radians(phi_deg))
    R = np.array([[c, -s], [s, c]])

    def f(d):
        Xr = np.array([0.15, 0.0]) - d
        return 100 * d - 50 * R @ (Xr - 0.3 * Xr / np.linalg.norm(Xr))

    return fsolve(f, [-0.03, -0.03])


def metrics(runs: dict[str, dict]) -> tuple[dict, list[dict]]:
    M: dict[str, dict] = {}
    checks: list[dict] = []
    if "fig4" in runs:
        m = contact_metrics(runs["fig4"])
        M["fig4"] = m
        checks.append(check("Fig. 4 steady contact force vs Ke(ys-yd)Kw/(Ke+Kw) = 19.80 N (rel.)",
                            m["steady_force_N"] / (100 * 0.2 * 1e4 / 10100) - 1, 0.01, "docs/paper.md §6.5"))
    for key, tr in runs.items():
        if key.startswith(("fig5", "fig6")):
            m = contact_metrics(tr)
            r = 0.1 if "r0.1" in key else 0.3
            Ko = float(key.split("Ko")[1]) if "Ko" in key else 100.0
            m["static_contact_condition"] = bool(100 * 0.2 > Ko * r)  # Ke(ys − yd) > Ko r (I11)
            if m["contact"]:
                exp = ncic_steady_force(Ko, r)
                m["steady_force_formula_N"] = exp
                if exp > 0:
                    checks.append(check(f"{key} steady force vs static formula (rel.)",
                                        m["steady_force_N"] / exp - 1, 0.01, "docs/paper.md §6.5"))
                else:  # touched on impact only: the static balance leaves the EE off the surface
                    checks.append(check(f"{key} steady force vs static formula (0 N) [N]", m["steady_force_N"],
                                        0.05, "docs/paper.md §6.5"))
            else:
                checks.append(check(f"{key}: no contact iff Ke(ys-yd) <= Ko r", float(m["static_contact_condition"]),
                                    0.0, "docs/paper.md I11"))
            if "fig4" in M and m["contact"]:
                checks.append(check(f"{key} peak force below conventional (N above)",
                                    max(0.0, m["peak_force_N"] - M["fig4"]["peak_force_N"]), 0.0, "paper Figs. 4-6"))
            M[key] = m
    for key, tr in runs.items():
        if key.startswith("fig8"):
            x = tr["X"][:, 0] - X0[0]
            left = np.flatnonzero(tr["active"][:, 0])
            M[key] = {"peak_displacement_m": float(x.min()),
                      "overshoot_after_exit_m": float(x[left[-1]:].max()) if left.size else 0.0}
    if "fig9_phi0" in runs:
        tr = runs["fig9_phi0"]
        t = tr["t"]
        x = tr["X"][:, 0] - X0[0]
        exact = -0.05 * (1 - (1 + 10 * t) * np.exp(-10 * t))
        M["fig9_phi0"] = {"x_at_0.1s": float(x[np.searchsorted(t, 0.1)]), "steady_m": float(x[-1])}
        checks.append(check("Fig. 9 (phi=0) max |x - x_closed_form| [m]", np.max(np.abs(x - exact)), 1e-6,
                            "docs/paper.md §6.1"))
        checks.append(check("Fig. 9 (phi=0) max |y - y0| [m]", np.max(np.abs(tr["X"][:, 1] - X0[1])), 1e-9,
                            "docs/paper.md §6.1"))
    for phi in (45, 90):
        key = f"fig9_phi{phi}"
        if key in runs:
            d = runs[key]["X"][-1, :2] - X0
            eq = fig9_equilibrium(phi)
            M[key] = {"final_dX_m": d.tolist(), "equilibrium_dX_m": eq.tolist()}
            checks.append(check(f"Fig. 9 (phi={phi}) final dX vs static equilibrium [m]",
                                float(np.linalg.norm(d - eq)), 1e-4, "docs/paper.md §6.1 table"))
    if "eq19_sine" in runs:
        tr = runs["eq19_sine"]
        late = tr["t"] > 2.0
        x = tr["X"][late, 0] - X0[0]
        xo = tr["objects"][late, 0, 0] - X0[0]
        ratio = np.ptp(x) / np.ptp(xo)
        M["eq19_sine"] = {"amplitude_ratio": float(ratio)}
        checks.append(check("eq. (19) amplitude ratio - 1/3", ratio - 1 / 3, 1e-3, "docs/paper.md §6.2"))
        checks.append(check("eq. (19) max |x - (x_o - r)/3| after transient [m]",
                            float(np.max(np.abs(x - (xo - 0.3) / 3))), 1e-6, "docs/paper.md §6.2"))
    if "outside" in runs:
        tr = runs["outside"]
        checks.append(check("object outside all spheres: max |X - X_d| [m]",
                            float(np.max(np.linalg.norm(tr["X"] - tr["Xd"], axis=1))), 1e-9, "docs/paper.md §6.3"))
    for key, alpha in (("fig11a", 1), ("fig11b", 0)):
        if key in runs:
            tr = runs[key]
            dev = np.linalg.norm(tr["X"] - tr["Xd"], axis=1)
            M[key] = {"alpha": alpha, "max_ee_deviation_m": float(dev.max()),
                      "max_joint_motion_rad": float(np.max(np.abs(tr["q"] - tr["q"][0])))}
    if "fig11a" in M:
        checks.append(check("Fig. 11a (alpha=1) max |X - X_d| [m]", M["fig11a"]["max_ee_deviation_m"], 1e-5,
                            "docs/paper.md §6.4"))
    if "fig11b" in M:
        checks.append(check("Fig. 11b (alpha=0) EE moves > 0.1 mm (margin, m)",
                            max(0.0, 1e-4 - M["fig11b"]["max_ee_deviation_m"]), 0.0, "docs/paper.md §6.4"))
    for key, tr in runs.items():
        if key.startswith("fig13"):
            x = tr["X"][:, 0] - X0[0]
            act = np.flatnonzero(tr["active"][:, 0])
            m = {"peak_displacement_m": float(x.min()), "max_virtual_inertia_kg": float(tr["Mo"][:, 0, 0, 0].max())}
            if act.size:
                e = act[-1] + 1
                m["overshoot_after_exit_m"] = float(max(0.0, x[e:].max()))
                if "_1d_" in key:
                    x0, v0, te = x[e], tr["Xdot"][e, 0], tr["t"][e]
                    tau = tr["t"][e:] - te
                    pred = (x0 + (v0 + 10 * x0) * tau) * np.exp(-10 * tau)
                    checks.append(check(f"{key}: post-exit x vs critically damped closed form [m]",
                                        float(np.max(np.abs(x[e:] - pred))), 1e-8, "docs/paper.md §6.6"))
                    checks.append(check(f"{key}: no overshoot, max x after exit [m]", m["overshoot_after_exit_m"],
                                        1e-6, "docs/paper.md §6.6"))
            M[key] = m
    return M, checks


# --- figures ---------------------------------------------------------------------------------
def arm_points(q: np.ndarray) -> np.ndarray:
    phi = np.cumsum(q)
    pts = [np.zeros(2)]
    for a in phi:
        pts.append(pts[-1] + 0.2 * np.array([np.cos(a), np.sin(a)]))
    return np.array(pts)


def figures(runs: dict[str, dict], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        files.append(name)

    def contact_fig(keys, labels, title, name):
        keys = [k for k in keys if k in runs]
        if not keys:
            return
        fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
        for k, lab in zip(keys, labels):
            tr = runs[k]
            ax[0].plot(tr["X"][:, 0], tr["X"][:, 1], label=lab)
            ax[1].plot(tr["t"], tr["X"][:, 1], label=lab)
            ax[2].plot(tr["t"], tr["f_ext"][:, 1], label=lab)
        ax[0].axhline(0, color="k", lw=2)
        ax[0].set(xlabel="x [m]", ylabel="y [m]", title="(a) end-effector path")
        ax[0].axis("equal")
        ax[1].set(xlabel="t [s]", ylabel="y [m]", title="(b) y(t)")
        ax[2].set(xlabel="t [s]", ylabel="F_ext,y [N]", title="(c) contact force")
        ax[2].legend()
        fig.suptitle(title)
        save(fig, name)

    contact_fig(["fig4"], ["conventional"], "Fig. 4 conventional impedance control", "fig04.png")
    for r in ("", "_r0.1"):
        contact_fig([f"fig5{r}_Ko{k}" for k in (100, 200, 300)] + ["fig4"],
                    [f"Ko={k}" for k in (100, 200, 300)] + ["conventional"],
                    f"Fig. 5 NCIC, virtual stiffness (r = {0.1 if r else 0.3} m)", f"fig05{r}.png")
        contact_fig([f"fig6{r}_Bo{b}" for b in (10, 50, 90)] + ["fig4"],
                    [f"Bo={b}" for b in (10, 50, 90)] + ["conventional"],
                    f"Fig. 6 NCIC, virtual viscosity (r = {0.1 if r else 0.3} m)", f"fig06{r}.png")
    keys = [k for k in ("fig8_Ko0", "fig8_Ko50", "fig8_Ko100") if k in runs]
    if keys:
        fig, ax = plt.subplots(figsize=(7, 4))
        for k in keys:
            ax.plot(runs[k]["t"], runs[k]["X"][:, 0], label=f"x(t), Ko={k.split('Ko')[1]}")
        ax.plot(runs[keys[0]]["t"], runs[keys[0]]["objects"][:, 0, 0], "k--", label="x_o(t)")
        ax.set(xlabel="t [s]", ylabel="x [m]", title="Fig. 8 end-effector for a moving object")
        ax.legend()
        save(fig, "fig08.png")
    keys = [k for k in ("fig9_phi0", "fig9_phi45", "fig9_phi90") if k in runs]
    if keys:
        fig, ax = plt.subplots(1, 2, figsize=(11, 4))
        for k in keys:
            tr = runs[k]
            ax[0].plot(tr["X"][:, 0] - X0[0], tr["X"][:, 1] - X0[1], label=f"phi={k.split('phi')[1]} deg")
            ax[1].plot(tr["t"], np.linalg.norm(tr["X"][:, :2] - X0, axis=1), label=f"phi={k.split('phi')[1]}")
        t = runs[keys[0]]["t"]
        ax[1].plot(t, 0.05 * (1 - (1 + 10 * t) * np.exp(-10 * t)), "k:", label="closed form (phi=0)")
        ax[0].plot([0.15], [0.0], "ro", label="object")
        ax[0].set(xlabel="dx [m]", ylabel="dy [m]", title="(a) step responses")
        ax[0].axis("equal")
        ax[0].legend()
        ax[1].set(xlabel="t [s]", ylabel="|dX| [m]", title="(b) displacement")
        ax[1].legend()
        fig.suptitle("Fig. 9 rotated virtual impedance R(phi)")
        save(fig, "fig09.png")
    for key, lab in (("fig11a", "(a) alpha = 1"), ("fig11b", "(b) alpha = 0")):
        if key not in runs:
            continue
        tr = runs[key]
        fig, ax = plt.subplots(figsize=(6, 5))
        idx = np.linspace(0, len(tr["t"]) - 1, 9).astype(int)
        for j, i in enumerate(idx):
            p = arm_points(tr["q"][i])
            ax.plot(p[:, 0], p[:, 1], "-o", ms=3, color=plt.cm.viridis(j / len(idx)), label=f"t={tr['t'][i]:.1f}")
        ax.plot(tr["objects"][:, 0, 0], tr["objects"][:, 0, 1], "r--", label="object")
        ax.plot(tr["X"][:, 0], tr["X"][:, 1], "k.", ms=2)
        ax.set(xlabel="x [m]", ylabel="y [m]", title=f"Fig. 11{lab}")
        ax.axis("equal")
        ax.legend(fontsize=7, loc="lower left")
        save(fig, f"{key.replace('fig', 'fig')}.png")
    keys = [k for k in ("fig13_M0.5", "fig13_M1.0", "fig13_M1.5") if k in runs]
    if keys:
        fig, ax = plt.subplots(1, 3, figsize=(14, 4))
        for k in keys:
            tr = runs[k]
            lab = f"M_max={k.split('_M')[1]}"
            ax[0].plot(tr["t"], tr["X"][:, 0], label=lab)
            Mo = tr["Mo"][:, 0, 0, 0]
            ax[1].plot(tr["t"], Mo, label=f"Mo, {lab}")
            ax[2].plot(tr["t"], 20 * Mo, label=f"Bo, {lab}")
            ax[2].plot(tr["t"], 100 * Mo, "--", label=f"Ko, {lab}")
        ax[0].plot(runs[keys[0]]["t"], runs[keys[0]]["objects"][:, 0, 0], "k--", label="x_o")
        ax[0].set(xlabel="t [s]", ylabel="x [m]", title="Fig. 13 end-effector (zeta=1, omega=10)")
        ax[0].legend(fontsize=7)
        ax[1].set(xlabel="t [s]", ylabel="Mo [kg]", title="Fig. 14 virtual inertia (28)")
        ax[2].set(xlabel="t [s]", ylabel="Bo [Ns/m], Ko [N/m]", title="Fig. 14 (26), (27)")
        ax[2].legend(fontsize=6)
        save(fig, "fig13_14.png")
    return files


def section5_checks(s5: dict) -> list[dict]:
    """Issue 3's Section V criteria from the simulated DD robot (docs/paper.md §4.4, §6.7)."""
    out = []
    f17 = s5.get("fig17", {})
    bos = sorted((int(k[2:]), v) for k, v in f17.items() if k.startswith("Bo"))
    for bo, m in bos:
        out.append(check(f"Fig. 17 Bo={bo}: max |X - X_v| with E_V above 4 mm [mm]",
                         max(0.0, m["max_err_with_EV_mm"] - 4.0), 0.0, "paper Sec. V, docs/paper.md §4.4"))
        out.append(check(f"Fig. 17 Bo={bo}: E_V shrinks the error by less than 2x (shortfall)",
                         max(0.0, 2.0 - m["max_err_without_EV_mm"] / m["max_err_with_EV_mm"]), 0.0,
                         "docs/paper.md §4.4"))
        out.append(check(f"Fig. 17 Bo={bo}: steady displacement vs -0.050 m [m]", m["steady_m"] + 0.05, 1e-3,
                         "docs/paper.md §6.7"))
    f19 = s5.get("fig19_20", {})
    if {"alpha0", "alpha1", "alpha1_no_joint_impedance"} <= set(f19):
        a0, a1, nj = f19["alpha0"], f19["alpha1"], f19["alpha1_no_joint_impedance"]
        out.append(check("Figs. 19/20: posture returns with joint impedance (final |q - q_d| < 20 % of removal) "
                         "[shortfall rad]", max(0.0, a1["final_joint_err_rad"] - 0.2 * a1["joint_disp_at_removal_rad"]),
                         0.0, "paper Sec. V"))
        out.append(check("Figs. 19/20: without joint impedance it does not return (> 80 % left) [shortfall rad]",
                         max(0.0, 0.8 * nj["joint_disp_at_removal_rad"] - nj["final_joint_err_rad"]), 0.0,
                         "paper Sec. V"))
        out.append(check("Figs. 19/20: alpha=1 moves the EE less than alpha=0 [excess mm]",
                         max(0.0, a1["max_ee_disp_mm"] - a0["max_ee_disp_mm"]), 0.0, "paper Sec. V"))
    if len(bos) > 1:
        over = [m["overshoot_mm"] for _, m in bos]
        out.append(check("Fig. 17: overshoot decreases as Bo grows (increase, mm)",
                         max(0.0, max(b - a for a, b in zip(over, over[1:]))), 0.0, "docs/paper.md §6.7"))
    return out


def write_results(out: Path, M: dict, checks: list[dict], files: list[str], extra: dict) -> None:
    data = {"metrics": M, "checks": checks, "figures": files, **extra}
    (out / "results.json").write_text(json.dumps(data, indent=2, default=float))
    L = ["# ncic: paper reproduction", "",
         f"{sum(c['pass'] for c in checks)}/{len(checks)} closed-form checks pass.", "",
         "| check | deviation | tolerance | pass | reference |", "|---|---|---|---|---|"]
    for c in checks:
        L.append(f"| {c['check']} | {c['deviation']:.3e} | {c['tolerance']:.0e} | "
                 f"{'yes' if c['pass'] else '**NO**'} | {c['reference']} |")
    L += ["", "## Metrics", "", "| run | metric | value |", "|---|---|---|"]
    for key, m in M.items():
        for name, v in m.items():
            vs = (f"{v:.4g}" if isinstance(v, float) else
                  ("[" + ", ".join(f"{x:.4g}" for x in v) + "]" if isinstance(v, list) else str(v)))
            L.append(f"| {key} | {name} | {vs} |")
    if extra.get("section5"):
        L += ["", "## Section V (simulated DD robot)", "", "```", json.dumps(extra["section5"], indent=1,
                                                                           default=float)[:20000], "```"]
    L += ["", "Figures: " + ", ".join(files)]
    (out / "results.md").write_text("\n".join(L) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results", help="output folder (default results/)")
    ap.add_argument("--quick", action="store_true", help="one run per figure")
    ap.add_argument("--workers", type=int, help="local Dask worker processes (default: one per core)")
    ap.add_argument("--jobs", type=int, dest="workers", help=argparse.SUPPRESS)  # the old name of --workers
    ap.add_argument("--scheduler", help="an existing Dask scheduler, tcp://HOST:PORT")
    ap.add_argument("--section", choices=["4", "5", "all"], default="all")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    M, checks, files, extra = {}, [], [], {}
    keys = [k for k in SWEEPS if not args.quick or k in QUICK] if args.section in ("4", "all") else []
    s5_figs: tuple[str, ...] = ()
    if args.section in ("5", "all"):
        try:
            sys.path.insert(0, str(ROOT / "tools"))
            import section5
        except ImportError as e:
            print(f"Section V: not available ({e})", file=sys.stderr)
        else:
            s5_figs = ("fig17", "fig19_20", "fig21")
    print(f"Section IV: {len(keys)} simulations; Section V: {len(s5_figs)} figures (simulated DD robot)",
          file=sys.stderr)
    runs, s5_runs = run_all(keys, args.workers, args.scheduler, s5_figs, args.quick)
    if keys:
        M, checks = metrics(runs)
        files = figures(runs, out)
    if s5_figs:  # as section5.run_section5, with the runs done on the engine
        (m17, tr17), (m1920, tr1920), (m21, tr21) = (s5_runs[f] for f in s5_figs)
        section5.plot_fig17(tr17, out / "fig17.png")
        section5.plot_fig19_20(tr1920, out / "fig19_20.png")
        section5.plot_fig21(tr21, out / "fig21.png")
        s5 = {"fig17": m17, "fig19_20": m1920, "fig21": m21, "figures": ["fig17.png", "fig19_20.png", "fig21.png"]}
        extra["section5"] = s5
        checks += s5.get("checks", []) or section5_checks(s5)
        files += s5.get("figures", [])
    extra["wall_s"] = time.monotonic() - t0
    write_results(out, M, checks, files, extra)
    n_pass = sum(c["pass"] for c in checks)
    print(f"\n{n_pass}/{len(checks)} checks pass; {len(files)} figures; results in {out}/results.md "
          f"({extra['wall_s']:.0f} s)")
    for c in checks:
        if not c["pass"]:
            print(f"  FAIL {c['check']}: {c['deviation']:.3e} > {c['tolerance']:.0e}")
    return 0 if n_pass == len(checks) else 1


if __name__ == "__main__":
    sys.exit(main())
