"""`ncic log stats`: control quality of one run, in one screen."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._series import stack, topic_messages
from .reader import scan


def _pct(a: np.ndarray) -> dict:
    if not len(a):
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(np.max(a))}


def _runs_time(t: np.ndarray, flag: np.ndarray) -> float:
    """Time [s] during which flag holds: Σ dt over samples whose flag is set (dt = next − this)."""
    if len(t) < 2:
        return 0.0
    dt = np.diff(t, append=t[-1] + np.median(np.diff(t)))
    return float(np.sum(dt[flag]))


def stats(path: str | Path) -> dict:
    """Loop jitter and overruns, torque saturation, per-sphere minimum object distance and peak
    virtual force, peak contact force, end-effector tracking error (max and RMS of |x − x_d|)."""
    s = scan(path)
    out: dict = {"path": str(path)}
    # -------- loop timing: jitter = |period − nominal|, nominal = median period
    t, msgs = topic_messages(s, "/loop")
    if msgs:
        period = np.array([m["period"] for m in msgs], dtype=float)
        compute = np.array([m["compute"] for m in msgs], dtype=float)
        nominal = float(np.median(period))
        out["loop"] = {
            "ticks": len(msgs), "period_s": nominal, "jitter_s": _pct(np.abs(period - nominal)),
            "compute_s": _pct(compute), "overruns": int(sum(bool(m.get("overrun")) for m in msgs)),
        }
    # -------- torque saturation from the optional saturated[] flags
    t, msgs = topic_messages(s, "/joint_state")
    if msgs:
        out["duration_s"] = float(t[-1] - t[0]) if len(t) > 1 else 0.0
        tau = stack(msgs, "torque")
        out["torque_peak"] = np.nanmax(np.abs(tau), axis=0).tolist() if tau.size else []
        if any("saturated" in m for m in msgs):
            sat = stack(msgs, "saturated") > 0.5
            out["saturation_s"] = {
                "any": _runs_time(t, sat.any(axis=1)),
                "per_joint": [_runs_time(t, sat[:, j]) for j in range(sat.shape[1])],
            }
        else:
            out["saturation_s"] = None
    # -------- spheres vs objects
    ts, smsgs = topic_messages(s, "/virtual_spheres")
    to, omsgs = topic_messages(s, "/objects")
    if smsgs:
        names = [sp["name"] for sp in smsgs[0]["spheres"]]
        peak = {n: 0.0 for n in names}
        dmin = {n: float("inf") for n in names}
        clear = {n: float("inf") for n in names}
        for k, m in enumerate(smsgs):
            obj = None
            if omsgs:
                j = int(np.searchsorted(to, ts[k], side="right")) - 1  # latest objects at or before t
                if j >= 0:
                    o = omsgs[j]
                    p = np.asarray(o["positions"], dtype=float).reshape(-1, 3)
                    valid = np.asarray(o.get("valid", [True] * len(p)), dtype=bool)
                    obj = p[valid[: len(p)]] if len(valid) == len(p) else p
            for sp in m["spheres"]:
                n = sp["name"]
                f = float(np.linalg.norm(sp["force"]))
                peak[n] = max(peak.get(n, 0.0), f)
                if obj is not None and len(obj):
                    d = float(np.min(np.linalg.norm(obj - np.asarray(sp["center"], dtype=float), axis=1)))
                    if d < dmin.get(n, np.inf):
                        dmin[n] = d
                        clear[n] = d - float(sp["radius"])
        out["spheres"] = {
            n: {"peak_force_N": peak[n],
                "min_distance_m": None if not np.isfinite(dmin[n]) else dmin[n],
                "min_clearance_m": None if not np.isfinite(clear[n]) else clear[n]}
            for n in peak
        }
    t, msgs = topic_messages(s, "/contact")
    if msgs:
        out["contact_peak_N"] = float(np.nanmax(np.linalg.norm(stack(msgs, "force", 3), axis=1)))
    t, msgs = topic_messages(s, "/end_effector")
    if msgs:
        e = np.linalg.norm(stack(msgs, "position", 3) - stack(msgs, "desired", 3), axis=1)
        out["tracking_error_m"] = {"max": float(np.nanmax(e)), "rms": float(np.sqrt(np.nanmean(e**2))),
                                   "t_max": float(t[int(np.nanargmax(e))])}
    return out


def format_stats(d: dict) -> str:
    us = 1e6
    L = [f"{d['path']}" + (f"  ({d['duration_s']:.3f} s)" if "duration_s" in d else "")]
    if "loop" in d:
        lp = d["loop"]
        j, c = lp["jitter_s"], lp["compute_s"]
        L.append(f"loop      {lp['ticks']} ticks at {lp['period_s'] * 1e3:.3f} ms; jitter p50/p99/max "
                 f"{j['p50'] * us:.1f}/{j['p99'] * us:.1f}/{j['max'] * us:.1f} µs; overruns {lp['overruns']}")
        L.append(f"compute   p50/p99/max {c['p50'] * us:.1f}/{c['p99'] * us:.1f}/{c['max'] * us:.1f} µs")
    if "torque_peak" in d:
        L.append("torque    peak |τ| " + " ".join(f"{x:.3g}" for x in d["torque_peak"]) + " N·m")
        sat = d.get("saturation_s")
        L.append("saturated " + ("n/a (no saturated[] in /joint_state)" if sat is None else
                                 f"{sat['any']:.3f} s any joint; per joint "
                                 + " ".join(f"{x:.3f}" for x in sat["per_joint"])))
    if "tracking_error_m" in d:
        e = d["tracking_error_m"]
        L.append(f"tracking  |x − x_d| max {e['max'] * 1e3:.3f} mm (t = {e['t_max']:.3f} s), "
                 f"RMS {e['rms'] * 1e3:.3f} mm")
    if "contact_peak_N" in d:
        L.append(f"contact   peak |F| {d['contact_peak_N']:.3f} N")
    if "spheres" in d:
        L.append(f"{'sphere':<16} {'peak |F| [N]':>12} {'min dist [m]':>13} {'clearance [m]':>14}")
        for n, v in d["spheres"].items():
            md = "—" if v["min_distance_m"] is None else f"{v['min_distance_m']:.4f}"
            mc = "—" if v["min_clearance_m"] is None else f"{v['min_clearance_m']:+.4f}"
            L.append(f"{n:<16} {v['peak_force_N']:>12.3f} {md:>13} {mc:>14}")
    return "\n".join(L)
