"""A sweep's results: one stored row per run (resume), ``results.csv``/``results.json``, a table.

``DIR/runs/<key>.json`` holds each finished run's row, written atomically the moment it
arrives, so a sweep stopped anywhere (Ctrl-C, a crash, a lost cluster) keeps every run it
finished and a re-run skips them. ``results.csv`` and ``results.json`` are rewritten from the
stored rows at the end of every sweep: one row per point, in point order, parameters first;
points not run yet (cancelled) have status ``pending``.
"""

from __future__ import annotations

import csv
import fnmatch
import json
import math
import os
from pathlib import Path
from typing import Any

from ncic.config import ConfigError
from ncic.sweep.points import Point
from ncic.sweep.task import FINISHED

#: the metric columns (glob patterns over the row's keys) when ``--metrics`` is not given
DEFAULT_METRICS = ["max_ee_deviation", "min_distance", "min_distance.*", "peak_virtual_force",
                   "peak_contact_force", "overshoot", "settling_time", "saturation", "fault"]
#: row keys that are bookkeeping, not metrics
META = ("run", "status", "error", "worker", "exit_code")


class RunStore:
    """``DIR/runs/<key>.json`` per finished run, ``DIR/logs/<key>.mcap`` per recorded run."""

    def __init__(self, out: str | Path) -> None:
        self.dir = Path(out)
        self.runs = self.dir / "runs"
        self.runs.mkdir(parents=True, exist_ok=True)

    def load(self, key: str) -> dict[str, Any] | None:
        p = self.runs / f"{key}.json"
        try:
            row = json.loads(p.read_text())
        except (OSError, ValueError):  # absent, or a torn write from a killed client: run it again
            return None
        return row if row.get("status") in FINISHED else None

    def save(self, row: dict[str, Any]) -> None:
        log = row.pop("_mcap", None)
        if log is not None:
            logs = self.dir / "logs"
            logs.mkdir(exist_ok=True)
            _atomic_write(logs / f"{row['run']}.mcap", log)
            row["log"] = str(Path("logs") / f"{row['run']}.mcap")
        if row.get("status") in FINISHED:
            _atomic_write(self.runs / f"{row['run']}.json", json.dumps(_jsonable(row), indent=1).encode())


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _jsonable(row: dict[str, Any]) -> dict[str, Any]:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}


def table_rows(points: list[Point], rows: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per point: ``run``, the parameters, then the run's row (or status ``pending``)."""
    out = []
    for p in points:
        r = rows.get(p.key) or {"status": "pending", "error": ""}
        out.append({"run": p.key, **p.params, **{k: v for k, v in r.items() if k != "run"}})
    return out


def metric_names(rows: list[dict[str, Any]], params: list[str]) -> list[str]:
    """Every metric column present in ``rows``, in first-seen order."""
    names: list[str] = []
    for r in rows:
        for k in r:
            if k not in META and k not in params and k not in names and k != "log":
                names.append(k)
    return names


def select_metrics(available: list[str], selection: list[str] | None) -> list[str]:
    """The columns ``selection`` names (glob patterns, in their order; default
    :data:`DEFAULT_METRICS`); an explicit name that matches nothing is a :class:`ConfigError`."""
    pats = selection or DEFAULT_METRICS
    out: list[str] = []
    for pat in pats:
        hits = [m for m in available if fnmatch.fnmatchcase(m, pat)]
        if not hits and selection and available:
            raise ConfigError(f"--metrics {pat}: no such metric; available: {', '.join(available)}")
        out += [h for h in hits if h not in out]
    if selection is None:  # one sphere: its own min_distance column repeats the overall one
        per = [m for m in out if m.startswith("min_distance.")]
        if len(per) == 1:
            out.remove(per[0])
    return out


def write_results(out: str | Path, table: list[dict[str, Any]], params: list[str], metrics: list[str],
                  meta: dict[str, Any]) -> tuple[Path, Path]:
    """``results.csv`` (run, parameters, the selected metrics, status, error) and
    ``results.json`` (``meta``, the column lists and every row with all its metrics)."""
    out = Path(out)
    cols = ["run", *params, *metrics, "status", "error"]
    csv_path, json_path = out / "results.csv", out / "results.json"
    tmp = csv_path.with_name(".results.csv.tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in table:
            w.writerow({c: _csv(r.get(c)) for c in cols})
    os.replace(tmp, csv_path)
    doc = {**meta, "parameters": params, "metrics": metrics,
           "all_metrics": metric_names(table, params), "rows": [_jsonable(r) for r in table]}
    _atomic_write(json_path, json.dumps(doc, indent=1).encode())
    return csv_path, json_path


def _csv(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return v


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, dict)):
        return json.dumps(v, separators=(",", ":"))
    s = str(v)
    return s if len(s) <= 40 else s[:37] + "..."


def sort_rows(table: list[dict[str, Any]], column: str | None, descending: bool = False) -> list[dict[str, Any]]:
    """Rows ordered by column ``by`` (numbers before text; missing and NaN values last)."""
    if not column:
        return list(table)

    def key(r):
        v = r.get(column)
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return (2, 0.0, "")
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return (0, -v if descending else v, "")
        return (1, 0.0, str(v))

    return sorted(table, key=key)


def format_table(table: list[dict[str, Any]], columns: list[str]) -> list[str]:
    """A plain fixed-width text table of ``columns``."""
    cells = [[_fmt(r.get(c)) for c in columns] for r in table]
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(columns)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(columns, widths))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, widths)) for row in cells]
    return lines
