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


def _spheres_loop(t_spheres, smsgs, t_objects, omsgs) -> dict:
    """Per sphere: peak |F|, minimum object distance and clearance (any message shapes)."""
    names = [sphere["name"] for sphere in smsgs[0]["spheres"]]
    peak = {n: 0.0 for n in names}
    dmin = {n: float("inf") for n in names}
    clear = {n: float("inf") for n in names}
    for k, m in enumerate(smsgs):
        obj = None
        if omsgs:
            j = int(np.searchsorted(t_objects, t_spheres[k], side="right")) - 1  # latest objects at or before t
            if j >= 0:
                o = omsgs[j]
                p = np.asarray(o["positions"], dtype=float).reshape(-1, 3)
                valid = np.asarray(o.get("valid", [True] * len(p)), dtype=bool)
                obj = p[valid[: len(p)]] if len(valid) == len(p) else p
        for sphere in m["spheres"]:
            n = sphere["name"]
            f = float(np.linalg.norm(sphere["force"]))
            peak[n] = max(peak.get(n, 0.0), f)
            if obj is not None and len(obj):
                d = float(np.min(np.linalg.norm(obj - np.asarray(sphere["center"], dtype=float), axis=1)))
                if d < dmin.get(n, np.inf):
                    dmin[n] = d
                    clear[n] = d - float(sphere["radius"])
    return {n: {"peak_force_N": peak[n],
                "min_distance_m": None if not np.isfinite(dmin[n]) else dmin[n],
                "min_clearance_m": None if not np.isfinite(clear[n]) else clear[n]}
            for n in peak}


def _spheres_vectorised(t_spheres, smsgs, t_objects, omsgs) -> dict | None:
    """:func:`_spheres_loop` with numpy when every message has the same spheres and object count
    (every log ncic writes); None otherwise. Same numbers: the same norms, minima and ties (the
    first minimum in time wins)."""
    names = [sphere["name"] for sphere in smsgs[0]["spheres"]]
    k = len(names)
    try:
        if any(len(m["spheres"]) != k for m in smsgs) or any(
                [sphere["name"] for sphere in m["spheres"]] != names for m in (smsgs[0], smsgs[-1])):
            return None
        c = np.array([[s["center"] for s in m["spheres"]] for m in smsgs], dtype=float).reshape(len(smsgs), k, 3)
        f = np.array([[s["force"] for s in m["spheres"]] for m in smsgs], dtype=float).reshape(len(smsgs), k, 3)
        r = np.array([[sphere["radius"] for sphere in m["spheres"]] for m in smsgs], dtype=float)
        if any([sphere["name"] for sphere in m["spheres"]] != names for m in smsgs):
            return None
    except (KeyError, ValueError, TypeError):
        return None
    fn = np.linalg.norm(f, axis=2)
    peak = np.fmax.reduce(fn, axis=0, initial=0.0)  # fmax: a NaN force is skipped, as max() skips it
    dmin = np.full(k, np.inf)
    clear = np.full(k, np.inf)
    if omsgs:
        pts = [np.asarray(o["positions"], dtype=float).reshape(-1, 3) for o in omsgs]
        p = len(pts[0])
        if any(len(x) != p for x in pts):
            return None
        val = []
        for o in omsgs:
            v = np.asarray(o.get("valid", [True] * p), dtype=bool)
            val.append(v if len(v) == p else np.ones(p, bool))
        positions, valid_mask = np.array(pts).reshape(len(pts), p, 3), np.array(val).reshape(len(pts), p)
        j = np.searchsorted(t_objects, t_spheres, side="right") - 1  # latest objects at or before t
        has = j >= 0
        if p and has.any():
            latest = j[has]
            d = np.linalg.norm(positions[latest][:, None, :, :] - c[has][:, :, None, :], axis=3)  # (n, k, p)
            d = np.where(valid_mask[latest][:, None, :], d, np.inf).min(axis=2)  # (n, k); NaN if any valid one is NaN
            d[np.isnan(d)] = np.inf  # ... and such a tick is skipped, as `d < dmin` skips it
            first = np.argmin(d, axis=0)  # the first tick reaching the minimum
            cols = np.arange(k)
            dmin = d[first, cols]
            clear = np.where(np.isfinite(dmin), dmin - r[has][first, cols], np.inf)
    return {n: {"peak_force_N": float(peak[i]),
                "min_distance_m": None if not np.isfinite(dmin[i]) else float(dmin[i]),
                "min_clearance_m": None if not np.isfinite(clear[i]) else float(clear[i])}
            for i, n in enumerate(names)}


def stats(path: str | Path) -> dict:
    """Loop jitter and overruns, torque saturation, per-sphere minimum object distance and peak
    virtual force, peak contact force, end-effector tracking error (max and RMS of |x − x_d|),
    the object source and its frames' latency (per tick, over the ticks with a frame)."""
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
    t_spheres, smsgs = topic_messages(s, "/virtual_spheres")
    t_objects, omsgs = topic_messages(s, "/objects")
    if smsgs:
        fast = _spheres_vectorised(t_spheres, smsgs, t_objects, omsgs)
        out["spheres"] = fast if fast is not None else _spheres_loop(t_spheres, smsgs, t_objects, omsgs)
    if omsgs and any("latency" in m for m in omsgs):  # the object source and its frames' latency
        lat = np.array([m.get("latency", np.nan) for m in omsgs], dtype=float)
        lat = lat[np.isfinite(lat)]
        out["objects"] = {"source": str(omsgs[-1].get("source", "")) or "unknown",
                          "latency_s": None if not lat.size else {
                              "p50": float(np.median(lat)), "p95": float(np.percentile(lat, 95)),
                              "max": float(lat.max())}}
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
    out = [f"{d['path']}" + (f"  ({d['duration_s']:.3f} s)" if "duration_s" in d else "")]
    if "loop" in d:
        loop = d["loop"]
        j, c = loop["jitter_s"], loop["compute_s"]
        out.append(f"loop      {loop['ticks']} ticks at {loop['period_s'] * 1e3:.3f} ms; jitter p50/p99/max "
                 f"{j['p50'] * us:.1f}/{j['p99'] * us:.1f}/{j['max'] * us:.1f} µs; overruns {loop['overruns']}")
        out.append(f"compute   p50/p99/max {c['p50'] * us:.1f}/{c['p99'] * us:.1f}/{c['max'] * us:.1f} µs")
    if "torque_peak" in d:
        out.append("torque    peak |τ| " + " ".join(f"{x:.3g}" for x in d["torque_peak"]) + " N·m")
        sat = d.get("saturation_s")
        out.append("saturated " + ("n/a (no saturated[] in /joint_state)" if sat is None else
                                 f"{sat['any']:.3f} s any joint; per joint "
                                 + " ".join(f"{x:.3f}" for x in sat["per_joint"])))
    if "tracking_error_m" in d:
        e = d["tracking_error_m"]
        out.append(f"tracking  |x − x_d| max {e['max'] * 1e3:.3f} mm (t = {e['t_max']:.3f} s), "
                 f"RMS {e['rms'] * 1e3:.3f} mm")
    if "contact_peak_N" in d:
        out.append(f"contact   peak |F| {d['contact_peak_N']:.3f} N")
    if "objects" in d:
        o, lat = d["objects"], d["objects"]["latency_s"]
        out.append(f"objects   source {o['source']}; frame latency " + (
            "unknown" if lat is None else
            f"p50/p95/max {lat['p50'] * 1e3:.2f}/{lat['p95'] * 1e3:.2f}/{lat['max'] * 1e3:.2f} ms"))
    if "spheres" in d:
        out.append(f"{'sphere':<16} {'peak |F| [N]':>12} {'min dist [m]':>13} {'clearance [m]':>14}")
        for n, v in d["spheres"].items():
            min_dist = "—" if v["min_distance_m"] is None else f"{v['min_distance_m']:.4f}"
            clearance = "—" if v["min_clearance_m"] is None else f"{v['min_clearance_m']:+.4f}"
            out.append(f"{n:<16} {v['peak_force_N']:>12.3f} {min_dist:>13} {clearance:>14}")
    return "\n".join(out)
