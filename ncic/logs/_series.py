"""Column extraction shared by info/stats/plot/export."""

from __future__ import annotations

import numpy as np

from .reader import LogScan


def flatten(msg, prefix: str = "", out: dict | None = None) -> dict:
    """{'position': [1, 2]} -> {'position.0': 1, 'position.1': 2}; nested dicts joined with '.'."""
    if out is None:
        out = {}
    if isinstance(msg, dict):
        for k, v in msg.items():
            flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
    elif isinstance(msg, list):
        for i, v in enumerate(msg):
            flatten(v, f"{prefix}.{i}" if prefix else str(i), out)
    else:
        out[prefix] = msg
    return out


def topic_messages(scan: LogScan, topic: str) -> tuple[np.ndarray, list[dict]]:
    """(t [s], messages) of one topic, t from the message's 't' (log time if absent)."""
    ts, msgs = [], []
    for _topic, ns, m in scan.decoded(topic):
        ts.append(float(m.get("t", ns / 1e9)) if isinstance(m, dict) else ns / 1e9)
        msgs.append(m)
    return np.asarray(ts, dtype=float), msgs


def stack(msgs: list[dict], key: str, width: int | None = None) -> np.ndarray:
    """Rows of msgs[i][key] as a float array (NaN-padded to the widest row)."""
    rows = [m.get(key) for m in msgs]
    w = width or max((len(r) for r in rows if isinstance(r, list)), default=0)
    a = np.full((len(rows), w), np.nan)
    for i, r in enumerate(rows):
        if isinstance(r, list) and r:
            k = min(len(r), w)
            a[i, :k] = np.asarray(r[:k], dtype=float)
    return a
