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
    """Write a PNG of exactly width_px × height_px. Without ``topic``: the paper-style overview of
    :func:`_overview`. With ``topic``: every numeric field of that topic vs time."""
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
        _overview(fig, s)
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=DPI, format="png")  # no bbox_inches: keeps the exact pixel size
    return out_png


def _arm_chain(tf_msgs: list[dict]) -> list[np.ndarray]:
    """Frame origins of each /tf message, in recorded order (base → links → end-effector)."""
    return [np.array([[track["translation"][k] for k in "xyz"] for track in m["transforms"]]) for m in tf_msgs]


def _overview(fig, s) -> None:
    """(a) x–y: arm postures from /tf (light → dark with time), end-effector path (desired
    dashed), object paths, virtual spheres at the end; (b) joint angles; (c) end-effector
    tracking error |x − x_d|; (d) |F_o| per sphere (spheres that never act are left out of the
    legend); (e) joint torques, with the contact force when there is any."""
    gs = fig.add_gridspec(3, 2, width_ratios=[1.0, 1.25])
    ax = fig.add_subplot(gs[0:2, 0])
    t_tf, tf_msgs = topic_messages(s, "/tf")
    if tf_msgs:
        chains = _arm_chain(tf_msgs)
        n = len(chains)
        picks = np.unique(np.linspace(0, n - 1, min(n, 9)).round().astype(int))
        for j, k in enumerate(picks):
            c = chains[k]
            shade = 0.8 - 0.65 * j / max(1, len(picks) - 1)
            ax.plot(c[:, 0], c[:, 1], "-o", color=str(shade), lw=1.6, ms=2.5, zorder=2,
                    label=f"arm, {t_tf[picks[0]]:.2f}–{t_tf[picks[-1]]:.2f} s" if j == len(picks) - 1 else None)
    t, ee_msgs = topic_messages(s, "/end_effector")
    x = x_desired = None
    if ee_msgs:
        x, x_desired = stack(ee_msgs, "position", 3), stack(ee_msgs, "desired", 3)
        ax.plot(x_desired[:, 0], x_desired[:, 1], "k--", lw=0.9, label="desired", zorder=3)
        ax.plot(x[:, 0], x[:, 1], "C0", lw=1.4, label="end effector", zorder=4)
    t_objects, objects = topic_messages(s, "/objects")
    if objects:
        pts = [np.asarray(m["positions"], float).reshape(-1, 3) for m in objects]
        for i in range(max(len(p) for p in pts)):
            track = np.array([p[i] for p in pts if len(p) > i])
            ax.plot(track[:, 0], track[:, 1], "C3", lw=1.0, label="objects" if i == 0 else None, zorder=3)
            ax.plot(track[-1, 0], track[-1, 1], "o", color="C3", ms=4)
    ts, spheres = topic_messages(s, "/virtual_spheres")
    if spheres:
        import matplotlib.patches as mpatches

        for q in spheres[-1]["spheres"]:
            ax.add_patch(mpatches.Circle(q["center"][:2], q["radius"], fill=False, lw=0.6, ls=":",
                                         color="C1" if q["active"] else "0.6", zorder=1))
    ax.set_aspect("equal", adjustable="datalim")
    _style(ax, "x [m]", "y [m]", "(a) arm, end-effector and objects (circles: spheres at the end)")
    ax.legend(fontsize=7, loc="best")
    # (b) joint angles
    ax = fig.add_subplot(gs[0, 1])
    t_joint, joint_state = topic_messages(s, "/joint_state")
    if joint_state:
        q = stack(joint_state, "position")
        for i in range(q.shape[1]):
            ax.plot(t_joint, q[:, i], lw=1.0, label=f"q{i + 1}")
        ax.legend(fontsize=7, ncol=min(q.shape[1], 7), loc="best")
    _style(ax, "t [s]", "q [rad]", "(b) joint angles")
    # (c) tracking error
    ax = fig.add_subplot(gs[1, 1])
    if ee_msgs:
        e = np.linalg.norm(x - x_desired, axis=1) * 1e3
        ax.plot(t, e, "C0", lw=1.0)
        ax.text(0.99, 0.95, f"max {np.nanmax(e):.3g} mm", transform=ax.transAxes, ha="right", va="top", fontsize=8)
    _style(ax, "t [s]", "|x − x_d| [mm]", "(c) end-effector tracking error")
    # (d) virtual forces
    ax = fig.add_subplot(gs[2, 0])
    if spheres:
        names = [q["name"] for q in spheres[0]["spheres"]]
        idle = 0
        for j, name in enumerate(names):
            f = np.array([np.linalg.norm(m["spheres"][j]["force"]) if len(m["spheres"]) > j else np.nan
                          for m in spheres])
            if np.nanmax(f) > 0:
                ax.plot(ts, f, lw=1.0, label=f"{name} (peak {np.nanmax(f):.1f} N)")
            else:
                idle += 1
        if idle:
            ax.plot([], [], " ", label=f"{idle} sphere(s) never active")
        ax.legend(fontsize=7, loc="best")
    _style(ax, "t [s]", "|F_o| [N]", "(d) virtual force per sphere")
    # (e) torques and contact
    ax = fig.add_subplot(gs[2, 1])
    if joint_state:
        tau = stack(joint_state, "torque")
        for i in range(tau.shape[1]):
            ax.plot(t_joint, tau[:, i], lw=0.9, label=f"τ{i + 1}")
        ax.legend(fontsize=7, ncol=min(tau.shape[1], 7), loc="upper left")
    t_contact, contact_msgs = topic_messages(s, "/contact")
    contact = False
    if contact_msgs:
        contact_force = np.linalg.norm(stack(contact_msgs, "force", 3), axis=1)
        contact = bool(np.nanmax(contact_force) > 0)
        if contact:
            ax2 = ax.twinx()
            ax2.plot(t_contact, contact_force, "k", lw=1.0, alpha=0.7, label="|F_c|")
            ax2.set_ylabel("contact |F_c| [N]")
            ax2.tick_params(direction="in", labelsize=8)
            ax2.legend(fontsize=7, loc="upper right")
    _style(ax, "t [s]", "τ [N m]", "(e) joint torque command" + (" and contact force" if contact else ""))
