"""``ncic sweep plot DIR --x KEY --y METRIC [--hue KEY]``: a metric against a parameter.

One curve per value of ``--hue`` (and per combination of any other swept parameter), the way
the paper's figures compare a family of designs (e.g. Fig. 5: one curve per Ko). Only runs
with a value of the metric are drawn (``ok`` and ``fault`` runs); faulted runs are marked ×.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from ncic.config import ConfigError

#: units of the metrics (``ncic.sweep.task``), for the axis label
UNITS = {"max_ee_deviation": "m", "max_joint_deviation": "rad", "min_distance": "m", "peak_virtual_force": "N",
         "peak_contact_force": "N", "overshoot": "m", "settling_time": "s", "saturation": "fraction of ticks",
         "sim_time": "s", "wall_time": "s"}


def _num(v) -> float | None:
    if isinstance(v, bool) or v is None:
        return None
    if isinstance(v, (int, float)):
        return float(v) if math.isfinite(float(v)) else None
    return None


def plot_sweep(folder: str | Path, x: str, y: str, *, hue: str | None = None, out: str | Path | None = None,
               logy: bool = False) -> Path:
    """Draw ``y`` against ``x`` from ``folder/results.json``; returns the PNG's path."""
    folder = Path(folder)
    src = folder / "results.json"
    if not src.is_file():
        raise ConfigError(f"{src}: not found (run `ncic sweep CONFIG --out {folder}` first)")
    doc = json.loads(src.read_text())
    params, rows = doc.get("parameters", []), doc.get("rows", [])
    names = set(doc.get("all_metrics", [])) | set(doc.get("metrics", []))
    if x not in params:
        raise ConfigError(f"--x {x}: not a parameter of this sweep ({', '.join(params) or 'none'})")
    if hue is not None and hue not in params:
        raise ConfigError(f"--hue {hue}: not a parameter of this sweep ({', '.join(params)})")
    if y not in names:
        raise ConfigError(f"--y {y}: not a metric of this sweep ({', '.join(sorted(names))})")
    others = [p for p in params if p not in (x, hue)]
    groups: dict[tuple, list[tuple[float, float, bool]]] = {}
    for r in rows:
        x_value, y_value = _num(r.get(x)), _num(r.get(y))
        if x_value is None or y_value is None:
            continue
        g = tuple(json.dumps(r.get(k)) for k in ([hue] if hue else []) + others)
        groups.setdefault(g, []).append((x_value, y_value, r.get("status") == "fault"))
    if not groups:
        raise ConfigError(f"--y {y}: no run of {folder} has a numeric value of it")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def short(k: str) -> str:  # controller.spheres[0].Ko -> spheres[0].Ko
        return ".".join(k.split(".")[-2:])

    fig, ax = plt.subplots(figsize=(6.0, 3.8))
    keys = ([hue] if hue else []) + others
    for i, (g, pts) in enumerate(sorted(groups.items(), key=lambda item: [_sortable(v) for v in item[0]])):
        pts.sort()
        label = ", ".join(f"{short(k)}={json.loads(v)}" for k, v in zip(keys, g)) or None
        c = f"C{i % 10}"
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", color=c, ms=4, label=label)
        bad = [p for p in pts if p[2]]
        if bad:
            ax.plot([p[0] for p in bad], [p[1] for p in bad], "x", color="k", ms=8)
    ax.set_xlabel(x)
    unit = UNITS.get(y.split(".")[0])
    ax.set_ylabel(f"{y} [{unit}]" if unit else y)
    if logy:
        ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.set_title(f"{Path(doc.get('config', '')).stem}: {y}", fontsize=10)
    if any(g for g in groups):
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(out) if out else folder / f"{_safe(y)}_vs_{_safe(x)}.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _sortable(v: str):
    val = json.loads(v)
    return (0, float(val), "") if _num(val) is not None else (1, 0.0, v)


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in name).strip("_")
