"""The object-source contract (hal/objects/base.py): the newest complete frame, its controller
stamp = tick time − the frame's age (fixed once per frame), lifecycle, and the config forms."""

from __future__ import annotations

import numpy as np
import pytest

from hal.objects.base import ObjectSource
from hal.objects.config import TransformCfg, parse_source, world_objects
from ncic.config import ConfigError, parse


class ManualSource(ObjectSource):
    kind = "manual"
    threaded = False

    def _on_configure(self) -> None:
        pass


def test_stamp_is_tick_time_minus_age_and_fixed_per_frame():
    src = ManualSource(["a"])
    now = {"t": 100.0}
    src.clock = lambda: now["t"]
    src.activate()
    r = src.read(5.0)
    assert not r.valid.any() and r.positions.shape == (1, 3)  # nothing yet: one invalid point
    src.publish([[1.0, 2.0, 3.0]], [True], capture=99.99)  # captured 10 ms ago (receiver clock)
    now["t"] = 100.002
    r = src.read(5.0)
    assert r.stamp == pytest.approx(5.0 - 0.012, abs=1e-12) and r.valid.tolist() == [True]
    now["t"] = 100.5
    assert src.read(5.5).stamp == r.stamp  # the same frame keeps its stamp (one estimator sample)
    src.publish([[1.0, 2.0, 3.0]], [True], capture=100.49)
    r2 = src.read(5.6)
    assert r2.stamp == pytest.approx(5.6 - 0.01, abs=1e-12)
    src.publish([[0.0, 0.0, 0.0]], [True], capture=now["t"] + 1.0)  # a clock ahead: never after the tick
    assert src.read(5.7).stamp == 5.7
    assert src.latency.summary()["latency_p50_s"] == pytest.approx(0.01, abs=1e-9)
    src.close()
    src.close()  # twice is fine
    assert src.state == "closed"


def test_controller_paced_frames_appear_at_their_stamp():
    src = ManualSource(["a"])
    src.activate()
    for i in range(3):
        src.publish([[float(i), 0, 0]], [True], capture=0.0, stamp=0.01 * i)
    assert src.read(0.0).positions[0, 0] == 0.0
    assert src.read(0.015).positions[0, 0] == 1.0 and src.read(0.015).stamp == 0.01
    assert src.read(1.0).positions[0, 0] == 2.0


def test_objects_list_and_mapping_forms():
    base = {"robot": {"name": "dd3"}}
    pts = [{"kind": "point", "position": [0.5, 0.1]}]
    a = parse({**base, "objects": pts})
    b = parse({**base, "objects": {"world": pts}})
    assert world_objects(a) == world_objects(b) and len(world_objects(a)) == 1
    with pytest.raises(ConfigError, match=r"^objects\[0\]\.position: expected 2"):
        parse({**base, "objects": [{"kind": "point", "position": [1.0]}]})
    with pytest.raises(ConfigError, match=r"^objects\.world\[0\]\.position: expected 2"):
        parse({**base, "objects": {"world": [{"kind": "point", "position": [1.0]}]}})
    with pytest.raises(ConfigError, match=r"^objects\.sauce: unknown key"):
        parse({**base, "objects": {"sauce": 1}})
    with pytest.raises(ConfigError, match=r"^objects\.source\.stale_s: must be > 0"):
        parse({**base, "objects": {"source": {"kind": "udp", "points": ["a"], "stale_s": 0}}})
    with pytest.raises(ConfigError, match=r"^objects\.source\.clock_offset_s: must be finite"):
        parse({**base, "objects": {"source": {"kind": "udp", "points": ["a"], "clock_offset_s": float("nan")}}})


def test_transform_forms_agree():
    rpy = TransformCfg(rpy_deg=[10.0, -20.0, 30.0], translation=[1, 2, 3]).as_matrix()
    R = rpy[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    # R = Rz(30) Ry(-20) Rx(10): the x axis goes to (cos30 cos20, sin30 cos20, sin20)
    c, s = np.cos, np.sin
    y, p = np.deg2rad(30), np.deg2rad(-20)
    np.testing.assert_allclose(R[:, 0], [c(y) * c(p), s(y) * c(p), -s(p)], atol=1e-12)
    assert np.allclose(TransformCfg(rotation=R.tolist(), translation=[1, 2, 3]).as_matrix(), rpy)
    assert np.allclose(TransformCfg(matrix=rpy.tolist()).as_matrix(), rpy)
    with pytest.raises(ConfigError, match=r"objects\.source\.transform: give one of matrix, rotation or rpy_deg"):
        parse_source({"kind": "udp", "points": ["a"], "transform": {"matrix": np.eye(4).tolist(), "rpy_deg": [0, 0, 0]}})
    bad = np.eye(4)
    bad[3, 0] = 1.0
    with pytest.raises(ConfigError, match=r"objects\.source\.transform\.matrix: last row must be"):
        parse_source({"kind": "udp", "points": ["a"], "transform": {"matrix": bad.tolist()}})
