"""Property-based fuzzing of every shipped config (issue 14, item 1).

For each shipped config (``config/demo.yaml``, ``panda_demo.yaml``, ``demo_can.yaml``, every
``config/paper/*``, every ``config/hardware/*`` with its drives simulated), hypothesis draws one
to three mutations of key paths: a hostile value (wrong type, ragged or deeply nested list,
empty string/list/mapping, null, NaN, ±inf, −0, 1e300 and other extreme magnitudes, huge
lists), a numeric value scaled by 10^k or negated, a required key deleted, an unknown key at
any level, a duplicated sphere name. The property, checked through ``ncic check`` in-process
(:func:`ncic.cli.main`, the real door, file on disk included):

* the config is refused: exit 2, one stderr line ``ncic: <where>: <what>`` whose ``where`` is
  the file or a key path starting at a top-level key (the mutated one or a schema key); or
* the config is valid: exit 0 — and then (for a bounded sample, so the suite stays fast) a
  50 ms ``ncic run --fast`` of it, in-process through the same ``main``, ends with exit 0 and
  no fault.

Hypothesis runs derandomized (a fixed sequence: CI is deterministic), without a deadline and
without an example database. ``EXAMPLES`` per config × 19 configs ≥ 2000 cases; the counts are
printed by the last test (``NCIC_FUZZ_REPORT=file.json`` writes them).

Examples hypothesis found are kept as regression cases in ``tests/bad_configs/`` (the corpus
test of ``test_config_errors.py`` runs them).
"""

from __future__ import annotations

import copy
import math
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from fuzz_support import COUNTS, OUTCOMES, assert_refused, call, hostile_values, report, unknown_keys
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ([ROOT / "config" / n for n in ("demo.yaml", "panda_demo.yaml", "demo_can.yaml")]
           + sorted((ROOT / "config" / "paper").glob("*.yaml")) + sorted((ROOT / "config" / "hardware").glob("*.yaml")))
EXAMPLES = 106  # × 19 configs = 2014 generated configs (the requirement: ≥ 2000)
RUN_ONE_IN = 8  # one valid mutant in this many is given the 50 ms run (~2 per config)
TOP_KEYS = {"name", "description", "seed", "robot", "controller", "objects", "backend", "loop", "record", "safety"}

_Dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
_WORK = Path(tempfile.mkdtemp(prefix="ncic_fuzz_"))


def _base(path: Path) -> dict[str, Any]:
    raw = yaml.safe_load(path.read_text())
    be = raw.get("backend", {})
    if be.get("kind") in ("can", "serial"):  # hardware templates: run them on simulated drives
        be["simulate"] = True
        for b in be.get("buses", []):
            b["interface"] = "virtual"
            b["channel"] = f"fuzz_{path.stem}_{b.get('name', 'can')}"
        for s in be.get("serial", []):
            s["port"] = "sim"
        # simulated drives share two cores with the whole suite: timeouts sized for a loaded CI
        be["timing"] = {**be.get("timing", {}), "reply_timeout": 0.05, "sdo_timeout": 2.0, "enable_timeout": 5.0,
                        "heartbeat_timeout": 2.0, "watchdog": 1.0}
    src = raw.get("objects", {}).get("source") if isinstance(raw.get("objects"), dict) else None
    if src and src.get("kind") == "udp":  # loopback only, the OS picks a free port (no clash between cases)
        src["host"], src["port"] = "127.0.0.1", _free_udp_port()
    if src and src.get("kind") == "camera" and "device" in src.get("capture", {}):
        # no camera here: the same tracker on a folder of frames (a dark 640x480 image with an LED)
        src["capture"] = {"images": str(_frames()), "fps": src["capture"].get("fps", 60), "pace": "controller"}
    raw.setdefault("record", {})["enabled"] = False
    return raw


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _frames() -> Path:
    """Three 640×480 grey frames with one bright blob (written once per test session)."""
    d = _WORK / "frames"
    if not d.exists():
        d.mkdir()
        v, u = np.mgrid[0:480, 0:640]
        img = (255 * np.exp(-((u - 329.9) ** 2 + (v - 233.2) ** 2) / (2 * 3.0**2))).astype(np.uint8)
        import cv2

        for i in range(3):
            cv2.imwrite(str(d / f"frame{i:03d}.png"), img)
    return d


BASES = {p.stem: _base(p) for p in SHIPPED}


@pytest.fixture(scope="module", autouse=True)
def _work_dir():
    """The module's scratch folder (the mutated files, the camera frames), removed at the end."""
    yield
    shutil.rmtree(_WORK, ignore_errors=True)


# --- mutations ------------------------------------------------------------------------------
def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node[:8]):  # the first elements of a (long) list stand for all
            out += _paths(v, prefix + (i,))
    return out


def _get(node: Any, path: tuple) -> Any:
    for p in path:
        node = node[p]
    return node


def _set(raw: dict, path: tuple, value: Any) -> None:
    _get(raw, path[:-1])[path[-1]] = value


def _fmt(path: tuple) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else ("." if out else "") + str(p)
    return out or "<root>"


@st.composite
def mutants(draw, name: str) -> tuple[dict, list[str], set[str]]:
    """(mutated raw config, description of each mutation, top-level keys touched)."""
    raw = copy.deepcopy(BASES[name])
    done: list[str] = []
    tops: set[str] = set()
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(raw) if p]
        path = draw(st.sampled_from(paths))
        old = _get(raw, path)
        kinds = ["value", "value", "value", "delete"]
        if isinstance(old, (int, float)) and not isinstance(old, bool):
            kinds += ["scale", "scale", "negate"]
        if isinstance(old, dict):
            kinds += ["unknown_key"]
        spheres = raw.get("controller", {}).get("spheres") if isinstance(raw.get("controller"), dict) else None
        if isinstance(spheres, list) and len(spheres) >= 2 and all(isinstance(s, dict) for s in spheres):
            kinds += ["duplicate_name"]
        kind = draw(st.sampled_from(kinds))
        if kind == "value":
            _set(raw, path, draw(hostile_values))
        elif kind == "scale":
            k = draw(st.integers(-320, 320))
            try:
                _set(raw, path, float(old) * 10.0**k)
            except OverflowError:
                _set(raw, path, math.inf)
        elif kind == "negate":
            _set(raw, path, -old)
        elif kind == "delete":
            parent = _get(raw, path[:-1])
            del parent[path[-1]]
        elif kind == "unknown_key":
            key = draw(unknown_keys)
            old[key] = draw(hostile_values)
            path = path + (key,)
        else:  # duplicate_name
            i, j = draw(st.sampled_from([(i, j) for i in range(len(spheres)) for j in range(len(spheres)) if i != j]))
            spheres[j]["name"] = spheres[i].get("name")
            path = ("controller", "spheres", j, "name")
        done.append(f"{kind} {_fmt(path)}")
        tops.add(str(path[0]))
    return raw, done, tops


def _check_one(name: str, raw: dict, done: list[str], tops: set[str], control: bool = False,
               draw_run=None) -> None:
    if not control:
        COUNTS[f"config:{name}"] += 1
    f = _WORK / f"{name}.yaml"
    try:
        f.write_text(yaml.dump(raw, Dumper=_Dumper, sort_keys=False, allow_unicode=False))
    except (yaml.YAMLError, ValueError, TypeError, RecursionError):  # not representable as YAML
        OUTCOMES["config:unrepresentable"] += 1
        return
    rc, out, err = call(["check", str(f)])
    ctx = f"{name} with {done}"
    if rc == 2:
        assert not control, f"{name}: the shipped config is refused: {err}"
        m = assert_refused(rc, err, ctx)
        where = m.group("where")
        head = where.split(".")[0].split("[")[0]
        assert where.startswith(str(f)) or head in TOP_KEYS | tops | {"<root>"}, f"{ctx}: {err!r}"
        OUTCOMES["config:refused"] += 1
        return
    assert rc == 0, f"{ctx}: ncic check exit {rc}: {err[-3000:]}"
    OUTCOMES["config:valid"] += 1
    if "allow_unstable is true" in out:  # the user overrode the stability verdict: a fault is allowed
        return
    if not control:
        # a bounded, deterministic sample of the valid mutants is run (the choice is drawn from
        # the example's own data, so a failing example replays and shrinks)
        if not draw_run():
            return
        OUTCOMES["config:valid_run"] += 1
    rc, out, err = call(["run", str(f), "--fast", "--quiet", "--no-record", "--duration", "0.05"])
    if rc == 1 and "FAULT (hal)" in err and any("backend.timing" in d for d in done):
        # a shortened wall-clock timeout (e.g. reply_timeout scaled to 50 µs) is a valid setting
        # that real drives would miss too: the run must end in the HAL fault's safe path, not pass
        OUTCOMES["config:timing_fault"] += 1
        return
    assert rc == 0 and "FAULT" not in err, f"{ctx}: a valid config's 50 ms run: exit {rc}: {err[-3000:]} {out[-1500:]}"


@pytest.mark.parametrize("name", list(BASES))
def test_shipped_config_unmutated_runs(name):
    """The control: every base config (hardware ones on simulated drives) checks and runs."""
    _check_one(name, copy.deepcopy(BASES[name]), ["none"], set(), control=True)


@pytest.mark.parametrize("name", list(BASES))
@settings(max_examples=EXAMPLES, derandomize=True, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data())
def test_mutated_config_refused_or_runs(name, data):
    raw, done, tops = data.draw(mutants(name))
    _check_one(name, raw, done, tops, draw_run=lambda: data.draw(st.integers(0, RUN_ONE_IN - 1)) == 0)


def test_fuzz_counts():
    """≥ 2000 generated configs in this module (when it runs whole)."""
    figures = report("config:")
    total = sum(v for k, v in figures.items() if k.startswith("config:"))
    if total < len(BASES) * (EXAMPLES // 2):
        pytest.skip("only part of the module ran")
    assert total >= 2000, figures
