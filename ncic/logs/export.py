"""`ncic log export`: one table per topic with flattened columns (``position.0`` …)."""

from __future__ import annotations

import csv
from pathlib import Path

from ._series import flatten
from .reader import scan


class ExportError(Exception):
    pass


def _file_stem(topic: str) -> str:
    return topic.strip("/").replace("/", "_") or "root"


def _cell(v):
    if isinstance(v, bool):
        return int(v)
    return "" if v is None else v


def export(path: str | Path, fmt: str = "csv", out_dir: str | Path = ".") -> dict[str, Path]:
    """Write ``<out_dir>/<topic>.csv`` (or .parquet) per topic: columns log_time_ns then the
    flattened message fields in order of first appearance; returns {topic: file}."""
    if fmt not in ("csv", "parquet"):
        raise ExportError(f"unknown format {fmt!r} (csv or parquet)")
    if fmt == "parquet":
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            raise ExportError(
                "parquet export needs pyarrow (pip install pyarrow); use --format csv"
            ) from None
    s = scan(path)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows: dict[str, list[dict]] = {}
    for channel in s.channels.values():
        rows.setdefault(channel.topic, [])
    for topic, stamp_ns, m in s.decoded():
        r = {"log_time_ns": stamp_ns}
        r.update(flatten(m))
        rows.setdefault(topic, []).append(r)
    written: dict[str, Path] = {}
    for topic, topic_rows in rows.items():
        cols: dict[str, None] = {"log_time_ns": None}
        for r in topic_rows:
            for k in r:
                cols.setdefault(k, None)
        names = list(cols)
        if fmt == "csv":
            f = out_dir / f"{_file_stem(topic)}.csv"
            with open(f, "w", newline="") as handle:
                w = csv.writer(handle)
                w.writerow(names)
                for r in topic_rows:
                    w.writerow([_cell(r.get(k)) for k in names])
        else:
            f = out_dir / f"{_file_stem(topic)}.parquet"
            table = pa.table({k: [r.get(k) for r in topic_rows] for k in names})
            pq.write_table(table, f)
        written[topic] = f
    return written
