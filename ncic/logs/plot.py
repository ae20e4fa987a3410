"""`ncic log plot`: one paper-style figure of a run (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._series import flatten, stack, topic_messages
from .reader import scan

DPI = 100


def _figure(width_px: int, height_px: int):
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_px / DPI, height_px / DPI), dpi=DPI)
    return fig


def _style(ax, xlabel: str, ylabel: str, title: str) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(True, lw=0.4, alpha=0.5)
    ax.tick_params(direction="in", labelsize=8)


def plot(path: str | Path, out_png: str | Path, topic: str | None = None,
         width_px: int = 1200, height_px: int = 900) -> Path:
    """Write a PNG of exactly width_px × height_px. Without ``topic``: (a) x–y end-effector path
    with the desired path and the objects, (b) end-effector position vs time (desired dashed),
    (c) virtual force magnitude per sphere, (d) contact force magnitude. With ``topic``: every
    numeric field of that topic vs time."""
    if width_px < 100 or height_px < 100:
        raise ValueError("plot size must be at least 100 × 100 px")
    s = scan(path)
    fig = _figure(width_px, height_px)
    if topic is not None:
        t, msgs = topic_messages(s, topic)
        if not msgs:
            raise ValueError(f"topic {topic!r} has no messages in {path}")
        ax = fig.add_subplot(1, 1, 1)
        cols: dict[str, list] = {}
        for m in msgs:
            for k, v in flatten(m).items():
                if k != "t" and isinstance(v, (int, float)):
                    cols.setdefault(k, []).append(float(v))
        for k, v in list(cols.items())[:24]:
            if len(v) == len(t):
                ax.plot(t, v, lw=0.8, label=k)
        _style(ax, "t [s]", topic, topic)
        if cols:
            ax.legend(fontsize=7, ncol=4)
    else:
        axs = fig.subplots(2, 2)
        t, ee = topic_messages(s, "/end_effector")
        ax = axs[0, 0]
        if ee:
            x, xd = stack(ee, "position", 3), stack(ee, "desired", 3)
            ax.plot(xd[:, 0], xd[:, 1], "k--", lw=0.9, label="desired")
            ax.plot(x[:, 0], x[:, 1], "C0", lw=1.2, label="end effector")
        to, ob = topic_messages(s, "/objects")
        if ob:
            pts = [np.asarray(m["positions"], float).reshape(-1, 3) for m in ob]
            n = max(len(p) for p in pts)
            for i in range(n):
                tr = np.array([p[i] for p in pts if len(p) > i])
                ax.plot(tr[:, 0], tr[:, 1], "C3", lw=0.8, label="objects" if i == 0 else None)
                ax.plot(tr[-1, 0], tr[-1, 1], "o", color="C3", ms=4)
        ax.set_aspect("equal", adjustable="datalim")
        _style(ax, "x [m]", "y [m]", "(a) end-effector path")
        ax.legend(fontsize=7)
        ax = axs[0, 1]
        if ee:
            for i, c in enumerate("xyz"):
                if np.nanmax(np.abs(x[:, i])) > 0 or np.nanmax(np.abs(xd[:, i])) > 0:
                    ax.plot(t, x[:, i], f"C{i}", lw=1.0, label=c)
                    ax.plot(t, xd[:, i], f"C{i}--", lw=0.8)
            ax.legend(fontsize=7)
        _style(ax, "t [s]", "position [m]", "(b) end-effector position (dashed: desired)")
        ax = axs[1, 0]
        ts, sp = topic_messages(s, "/virtual_spheres")
        if sp:
            names = [q["name"] for q in sp[0]["spheres"]]
            for j, name in enumerate(names):
                f = [np.linalg.norm(m["spheres"][j]["force"]) if len(m["spheres"]) > j else np.nan
                     for m in sp]
                ax.plot(ts, f, lw=0.9, label=name)
            ax.legend(fontsize=7, ncol=2)
        _style(ax, "t [s]", "|F_o| [N]", "(c) virtual force per sphere")
        ax = axs[1, 1]
        tc, ct = topic_messages(s, "/contact")
        if ct:
            ax.plot(tc, np.linalg.norm(stack(ct, "force", 3), axis=1), "C4", lw=1.0)
        _style(ax, "t [s]", "|F_c| [N]", "(d) contact force")
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=DPI, format="png")  # no bbox_inches: keeps the exact pixel size
    return out_png
