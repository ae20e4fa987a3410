"""The points of a sweep: ``--grid``, ``--zip``, ``--samples``/``--range`` → validated ``--set`` lists.

A point is the base config plus ``--set KEY=VALUE`` assignments (the same parser as ``ncic run
--set``), validated exactly as ``ncic run`` would (schema, then the checks that need the robot,
by building the :class:`~ncic.runner.Session` without running it), all before any run starts:
a bad key or value is a :class:`~ncic.config.ConfigError` naming the key path (exit 2).

Each point is keyed by the SHA-256 of its *resolved* config (the validated model as canonical
JSON), so two spellings of the same value (``100`` and ``100.0``) are one run, and a re-run of
a sweep finds the runs it already has.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ncic.config import _SET_RE, ConfigError, RunConfig, apply_set, load_raw, parse

_KEY_RE = re.compile(r"^[A-Za-z_]\w*(?:\[\d+\])*(?:\.[A-Za-z_]\w*(?:\[\d+\])*)*$")


@dataclass
class Point:
    """One run of a sweep: its swept parameters, the ``--set`` list that makes it, its config."""

    index: int
    params: dict[str, Any]
    sets: list[str]
    raw: dict[str, Any] = field(repr=False)
    key: str = ""
    config_path: str = ""
    base_dir: str = ""

    def command(self) -> str:
        """The equivalent single run (same summary to 1e-12, see ``tests/test_sweep.py``)."""
        sets = " ".join(f"--set {shlex.quote(s)}" for s in self.sets)
        return f"ncic run {shlex.quote(self.config_path)} {sets} --fast --no-record".replace("  ", " ")


def split_values(text: str) -> list[str]:
    """Split ``V1,V2,...`` at the commas outside brackets, braces and quotes, so that YAML
    values such as ``[200, 200]`` or ``{kind: hold}`` stay whole."""
    out, depth, quote, cur = [], 0, "", []
    for char in text:
        if quote:
            quote = "" if char == quote else quote
        elif char in "'\"":
            quote = char
        elif char in "[{":
            depth += 1
        elif char in "]}":
            depth -= 1
        elif char == "," and depth == 0:
            out.append("".join(cur).strip())
            cur = []
            continue
        cur.append(char)
    out.append("".join(cur).strip())
    return out


def _key_value(spec: str, option: str) -> tuple[str, str]:
    key, sep, rest = spec.partition("=")
    key = key.strip()
    if not sep or not _KEY_RE.fullmatch(key):
        raise ConfigError(f"{option} {spec!r}: expected KEY.PATH[INDEX]=" +
                          ("V1,V2,..." if option == "--grid" else "LO:HI"))
    return key, rest


def parse_grid(spec: str) -> tuple[str, list[str]]:
    """``KEY=V1,V2,...`` → ``(KEY, [V1, V2, ...])`` (the values as YAML text)."""
    key, rest = _key_value(spec, "--grid")
    values = split_values(rest)
    if not rest.strip() or any(v == "" for v in values):
        raise ConfigError(f"--grid {key}: empty value in {rest!r}")
    for v in values:
        try:
            yaml.safe_load(v)
        except yaml.YAMLError as e:
            raise ConfigError(f"--grid {key}: value {v!r} is not valid YAML ({getattr(e, 'problem', e)})") from None
    return key, values


def parse_range(spec: str) -> tuple[str, float, float]:
    """``KEY=LO:HI`` → ``(KEY, LO, HI)`` with finite LO < HI."""
    key, rest = _key_value(spec, "--range")
    lo_s, sep, hi_s = rest.partition(":")
    try:
        lo, hi = float(lo_s), float(hi_s)
    except ValueError:
        lo = hi = float("nan")
    if not sep or not (lo < hi) or abs(lo) == float("inf") or abs(hi) == float("inf"):
        raise ConfigError(f"--range {key}: expected finite LO:HI with LO < HI, got {rest!r}")
    return key, lo, hi


def sample_values(ranges: list[tuple[str, float, float]], n: int, seed: int = 0) -> list[list[tuple[str, float]]]:
    """``n`` quasi-random points over the box of ``ranges``: a scrambled Halton sequence
    (scipy.stats.qmc), deterministic for a given ``seed``; each coordinate in [LO, HI)."""
    from scipy.stats import qmc

    u = qmc.Halton(d=len(ranges), scramble=True, seed=seed).random(n)
    lo = [r[1] for r in ranges]
    hi = [r[2] for r in ranges]
    x = qmc.scale(u, lo, hi)
    return [[(k, float(v)) for (k, _, _), v in zip(ranges, row)] for row in x]


def config_key(cfg: RunConfig) -> str:
    """The run's identity: SHA-256 (first 16 hex digits) of the resolved config as canonical JSON."""
    text = json.dumps(cfg.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _combos(grids: list[tuple[str, list[str]]], zip_: bool) -> list[list[tuple[str, str]]]:
    if not grids:
        return [[]]
    keys = [k for k, _ in grids]
    dup = {k for k in keys if keys.count(k) > 1}
    if dup:
        raise ConfigError(f"--grid {sorted(dup)[0]}: given more than once")
    if zip_:
        n = {len(v) for _, v in grids}
        if len(n) != 1:
            lens = ", ".join(f"{k}: {len(v)}" for k, v in grids)
            raise ConfigError(f"--zip: every --grid needs the same number of values ({lens})")
        return [[(k, values[i]) for k, values in grids] for i in range(n.pop())]
    return [list(zip(keys, combo)) for combo in itertools.product(*(values for _, values in grids))]


def build_points(config: str | Path, grids: list[str] = (), *, zip_: bool = False, samples: int = 0,
                 ranges: list[str] = (), sets: list[str] = (), duration: float | None = None,
                 seed: int = 0, validate: bool = True) -> list[Point]:
    """Every point of a sweep, validated; a bad one raises :class:`ConfigError` naming it.

    The points are the cartesian product of the ``--grid`` values (or their element-wise
    ``zip_``), times ``samples`` quasi-random points over the ``--range`` boxes; ``sets`` apply
    to every point first, ``duration`` is ``--set loop.duration=...``. Points whose resolved
    configs are equal are one point (the first). ``validate`` builds each point's Session (the
    robot-dependent checks of ``ncic run``; a few ms each) — nothing is run.
    """
    path = Path(config)
    base = load_raw(path)
    base.pop("_source", None)
    parsed_grids = [parse_grid(g) for g in grids]
    parsed_ranges = [parse_range(r) for r in ranges]
    if samples and not parsed_ranges:
        raise ConfigError("--samples: needs at least one --range KEY=LO:HI")
    if parsed_ranges and not samples:
        raise ConfigError("--range: needs --samples N")
    if samples < 0:
        raise ConfigError("--samples: must be > 0")
    both = {k for k, _ in parsed_grids} & {k for k, _, _ in parsed_ranges}
    if both:
        raise ConfigError(f"--range {sorted(both)[0]}: also given as --grid")
    fixed = list(sets)
    if duration is not None:
        if not duration > 0:
            raise ConfigError("--duration: must be > 0")
        fixed.append(f"loop.duration={duration!r}")
    for s in fixed:
        if not _SET_RE.match(s.strip()):
            raise ConfigError(f"--set {s!r}: expected KEY.PATH[INDEX]=VALUE")
    grid_combos = _combos(parsed_grids, zip_)
    sample_combos = ([[(k, repr(v)) for k, v in row] for row in sample_values(parsed_ranges, samples, seed)]
                     if samples else [[]])
    base_dir = path.resolve().parent
    points: list[Point] = []
    seen: set[str] = set()
    for combo in (g + s for g in grid_combos for s in sample_combos):
        assign = [f"{k}={v}" for k, v in combo]
        raw = copy.deepcopy(base)
        where = (" (sweep point " + ", ".join(assign) + ")") if assign else ""
        try:
            for s in fixed + assign:
                apply_set(raw, s)
            cfg = parse(raw)
            if validate:
                _validate_session(cfg, base_dir)
        except ConfigError as e:
            raise ConfigError(f"{' '.join(str(e).split())}{where}") from None
        key = config_key(cfg)
        if key in seen:
            continue
        seen.add(key)
        params = {k: (yaml.safe_load(v) if isinstance(v, str) else v) for k, v in combo}
        points.append(Point(index=len(points), params=params, sets=fixed + assign, raw=raw, key=key,
                            config_path=str(config), base_dir=str(base_dir)))
    return points


def _validate_session(cfg: RunConfig, base_dir: Path) -> None:
    """What ``ncic run`` checks before anything moves (robot, shapes, backend), without running."""
    from ncic.runner import Session

    Session(cfg, base_dir=base_dir, fast=True, progress=False, record=False)  # as `ncic check` does
