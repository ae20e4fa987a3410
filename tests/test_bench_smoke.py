"""Smoke test of tools/bench.py: one tick case end to end, the JSON it writes, no timing asserted.

What is checked is structure and the benchmark's own invariants, never a speed: every timed
call recomputed the law (``recomputed`` = 1: the held-torque path would make the tick look
free), the object was inside a sphere (the force branch ran), ``ratio`` is the quotient of
the medians it reports, and a target row exists for the ratio with a verdict.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "tools" / "bench.py"


@pytest.fixture(scope="module")
def quick_tick(tmp_path_factory) -> tuple[dict, str]:
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    p = subprocess.run([sys.executable, str(BENCH), "--quick", "--only", "tick.planar4_1sphere", "--json", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(out.read_text()), p.stdout


def test_tick_case_keys(quick_tick):
    res, _ = quick_tick
    assert res["meta"]["quick"] is True
    assert res["meta"]["items"] == ["tick.planar4_1sphere"]
    r = res["tick"]["planar4_1sphere"]
    for k in ("tick_us", "floor_us", "policy_us"):
        assert set(r[k]) >= {"median", "p99"}
        assert 0 < r[k]["median"] <= r[k]["p99"]
    assert r["ratio"] == pytest.approx(r["tick_us"]["median"] / r["floor_us"]["median"])
    assert r["policy_ratio"] == pytest.approx(r["policy_us"]["median"] / r["floor_us"]["median"])
    assert r["n"] == 500
    assert r["recomputed"] == 1.0          # every timed step recomputed (no held torque)
    assert r["active_spheres"] == 1 and r["spheres"] == 1   # fig09: the object is inside the EE circle
    assert r["dof"] == 4 and r["point_frames"] == 1 and r["task_space"] == "planar_xy"
    # only the selected item ran
    assert "sim" not in res and "soak" not in res and "startup" not in res


def test_targets_and_table(quick_tick):
    res, stdout = quick_tick
    rows = {t["name"]: t for t in res["targets"]}
    assert set(rows) == {"tick.planar4_1sphere.ratio", "tick.planar4_1sphere.p99_over_median"}
    row = rows["tick.planar4_1sphere.ratio"]
    assert row["target"] == "<= 3"
    assert row["pass"] == (row["value"] <= 3.0)
    assert row["verdict"] in ("pass", "MISS")
    assert "planar4_1sphere" in stdout and row["verdict"] in stdout
    p99 = rows["tick.planar4_1sphere.p99_over_median"]
    r = res["tick"]["planar4_1sphere"]
    assert p99["target"] == "<= 2" and p99["value"] == pytest.approx(r["tick_us"]["p99"] / r["tick_us"]["median"])
    # the floor is the tick's own Pinocchio calls; the old per-frame floor is kept beside it
    assert r["floor"] == "computeAllTerms + computeJointJacobiansTimeVariation"
    assert r["ratio_frames"] == pytest.approx(r["tick_us"]["median"] / r["floor_frames_us"]["median"])
    assert r["floor_frames_us"]["median"] > r["floor_us"]["median"]


def test_selection_and_skip():
    sys.path.insert(0, str(ROOT / "tools"))
    try:
        import bench
    finally:
        sys.path.pop(0)
    names = bench.all_names()
    assert bench.selected(names, "tick.*") == [n for n in names if n.startswith("tick.")]
    assert bench.selected(names, "sim.fig11,soak") == ["sim.fig11", "soak"]
    assert bench.selected(names, "sim") == ["sim.fig11", "sim.panda"]
    assert bench.selected(names, "nothing") == []
    from ncic.model import TASK_ROWS

    case = bench.tick_case("panda_pose_8spheres")
    if "pose" not in TASK_ROWS:
        assert case == "task_space pose not implemented"
    else:
        assert case.raw["robot"]["task_space"] == "pose"
    panda = bench.tick_case("panda_translation_8spheres")
    assert len(panda.raw["controller"]["spheres"]) == 8
    assert len({s["name"] for s in panda.raw["controller"]["spheres"]}) == 8
