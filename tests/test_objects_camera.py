"""The camera source on images rendered here through known geometry: the LED on the task plane
(a Gaussian spot on a noisy background, placed by a known homography), ArUco markers at known
poses (the marker projected by a known pinhole camera), a rendered video driving a run, and the
config errors of a camera (exit 2 with the key path)."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

cv2 = pytest.importorskip("cv2")

from hal.objects.config import parse_tracker  # noqa: E402
from hal.objects.vision import ArucoTracker, HomographyError, LedPlaneTracker, PlaneHomography  # noqa: E402
from ncic.cli import main  # noqa: E402
from ncic.config import load_raw, parse  # noqa: E402
from ncic.runner import Session  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

# world (x, y) on the plane -> pixel: a camera looking obliquely at the table (a true perspective map)
H_TRUE = np.array([[520.0, 60.0, -20.0], [-30.0, -480.0, 250.0], [0.15, 0.25, 1.0]])
W, H = 640, 480


def to_pixel(xy, scale: float = 1.0) -> np.ndarray:
    p = np.c_[np.atleast_2d(xy), np.ones(len(np.atleast_2d(xy)))] @ (np.diag([scale, scale, 1.0]) @ H_TRUE).T
    return p[:, :2] / p[:, 2:3]


def corr(points, scale: float = 1.0) -> list[dict]:
    return [{"pixel": to_pixel(w, scale)[0].tolist(), "world": list(w)} for w in points]


CORNERS = [(0.1, -0.3), (0.9, -0.3), (0.9, 0.35), (0.1, 0.35), (0.5, 0.0)]


def led_tracker_cfg(scale: float = 1.0, **kw):
    return {"kind": "led_plane", "threshold": 120, "correspondences": corr(CORNERS, scale), **kw}


def render_led(uv, rng, sigma=2.0, peak=230.0, bg=30.0, noise=6.0, size=(W, H), background=None) -> np.ndarray:
    """A Gaussian spot of ``peak`` grey levels at pixel ``uv`` on ``bg`` + Gaussian noise (σ ``noise``),
    or on a given float ``background``; the spot is evaluated in a ±6σ window (beyond it, it is below
    1e-7 grey levels)."""
    w, h = size
    base = background if background is not None else bg + rng.normal(0, noise, (h, w))
    img = np.clip(np.rint(base), 0, 255).astype(np.uint8)
    r = int(np.ceil(6 * sigma))
    x0, x1 = max(0, int(uv[0]) - r), min(w, int(uv[0]) + r + 2)
    y0, y1 = max(0, int(uv[1]) - r), min(h, int(uv[1]) + r + 2)
    y, x = np.mgrid[y0:y1, x0:x1]
    spot = base[y0:y1, x0:x1] + peak * np.exp(-((x - uv[0]) ** 2 + (y - uv[1]) ** 2) / (2 * sigma**2))
    img[y0:y1, x0:x1] = np.clip(np.rint(spot), 0, 255).astype(np.uint8)
    return img


def test_homography_from_correspondences_and_its_errors():
    Hm = PlaneHomography([c["pixel"] for c in corr(CORNERS)], CORNERS)
    err = Hm.reprojection()
    assert err["max_m"] < 1e-6 and err["max_px"] < 1e-3  # exact correspondences: exact fit (to the solver)
    np.testing.assert_allclose(Hm.to_plane(to_pixel([0.3, 0.1])), [[0.3, 0.1]], atol=1e-6)
    with pytest.raises(HomographyError, match="at least 4"):
        PlaneHomography([[0, 0], [1, 0], [0, 1]], [[0, 0], [1, 0], [0, 1]])
    line = [(0.1 * i, 0.2 * i) for i in range(5)]  # collinear: no unique H
    with pytest.raises(HomographyError, match="degenerate"):
        PlaneHomography([c["pixel"] for c in corr(line)], line)


def test_led_plane_error_below_1_mm_over_the_plane():
    rng = np.random.default_rng(0)
    tr = LedPlaneTracker(parse_tracker(led_tracker_cfg()))
    errs = []
    for x in np.linspace(0.15, 0.85, 6):
        for y in np.linspace(-0.25, 0.3, 5):
            uv = to_pixel([x, y])[0] + rng.uniform(-0.5, 0.5, 2)  # sub-pixel positions
            xy_true = PlaneHomography([c["pixel"] for c in corr(CORNERS)], CORNERS).to_plane(uv)[0]
            pos, valid = tr(render_led(uv, rng))
            assert valid[0]
            errs.append(np.linalg.norm(pos[0, :2] - xy_true))
    # the plane spans 0.8 m over ~430 px (about 1.9 mm per pixel): sub-pixel centroids are needed
    print(f"led_plane: max error {max(errs) * 1e3:.3f} mm over {len(errs)} positions")
    assert max(errs) <= 1e-3, f"max error {max(errs) * 1e3:.3f} mm"
    pos, valid = tr(render_led(to_pixel([0.5, 0.0])[0], rng, peak=0.0))  # no LED
    assert not valid[0]


DICT = "DICT_4X4_50"
K = np.array([[900.0, 0, 480.0], [0, 900.0, 360.0], [0, 0, 1]])


def rot(rx, ry, rz) -> np.ndarray:
    """Marker orientation in the camera: a tilt (Rodrigues vector) of a marker facing the camera
    (its z axis towards the camera, its y axis up in the image: Rx(π))."""
    return cv2.Rodrigues(np.array([rx, ry, rz], dtype=float))[0] @ np.diag([1.0, -1.0, -1.0])


def render_marker(marker_id, size, R, t, shape=(720, 960), ss=3, rng=None) -> np.ndarray:
    """The marker (with a white quiet zone) on a grey background, through K [R | t]; rendered at
    ``ss`` times the resolution and averaged down (area sampling, as a sensor integrates)."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, DICT))
    n = 600
    m = cv2.aruco.generateImageMarker(d, marker_id, n, borderBits=1)
    pad = n // 4
    img = cv2.copyMakeBorder(m, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    c = (n + 2 * pad - 1) / 2.0  # the marker's centre in its image
    s = n / size  # marker-image pixels per metre
    A = np.array([[1 / s, 0, -c / s], [0, -1 / s, c / s], [0, 0, 1]])  # marker pixel -> marker plane (X, Y, 1)
    S = np.diag([ss, ss, 1.0])
    Hm = S @ K @ np.c_[R[:, :2], t] @ A
    # the pixel grid: a warp maps pixel centres; shift by half a pixel between the two resolutions
    half = np.array([[1, 0, (ss - 1) / 2], [0, 1, (ss - 1) / 2], [0, 0, 1]])
    big = cv2.warpPerspective(img, half @ Hm, (shape[1] * ss, shape[0] * ss), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=110)
    out = cv2.resize(big, (shape[1], shape[0]), interpolation=cv2.INTER_AREA).astype(float)
    if rng is not None:
        out += rng.normal(0, 2.0, out.shape)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def aruco_cfg(**kw):
    return {"kind": "aruco", "dictionary": DICT, "marker_size": 0.12, "markers": [{"id": 7, "name": "tool"}],
            "intrinsics": {"fx": 900.0, "fy": 900.0, "cx": 480.0, "cy": 360.0}, **kw}


def test_aruco_error_below_2_mm_at_1_m():
    rng = np.random.default_rng(1)
    ext = {"rpy_deg": [180.0, 0.0, 90.0], "translation": [0.5, 0.0, 1.2]}  # camera 1.2 m above, looking down
    tr = ArucoTracker(parse_tracker(aruco_cfg(extrinsics=ext)))
    T = tr.T
    errs = []
    for t, ang in [((0.0, 0.0, 1.0), (0, 0, 0)), ((0.15, -0.1, 1.0), (0.3, -0.2, 0.5)),
                   ((-0.2, 0.12, 1.05), (-0.25, 0.35, -1.0)), ((0.05, 0.18, 0.95), (0.4, 0.1, 2.0))]:
        R, tv = rot(*ang), np.array(t)
        pos, valid = tr(render_marker(7, 0.12, R, tv, rng=rng))
        assert valid[0]
        errs.append(np.linalg.norm(pos[0] - (T[:3, :3] @ tv + T[:3, 3])))
    print(f"aruco: max error {max(errs) * 1e3:.3f} mm over {len(errs)} poses")
    assert max(errs) <= 2e-3, f"max error {max(errs) * 1e3:.2f} mm"
    pos, valid = tr(render_marker(8, 0.12, rot(0, 0, 0), np.array([0, 0, 1.0])))  # another id: not tracked
    assert not valid[0]


# --- a rendered video through a run ---------------------------------------------------------
CENTER, AMP, PERIOD = np.array([0.47638037, 0.11720439]), np.array([0.3, 0.0]), 4.0


def write_video(path: Path, fps: float, duration: float, scale: float = 0.5) -> None:
    """The LED's sweep at ``scale`` × 640×480 (half: 320×240, about 3.7 mm per pixel)."""
    rng = np.random.default_rng(2)
    w, h = int(W * scale), int(H * scale)
    bank = [30.0 + rng.normal(0, 6.0, (h, w)) for _ in range(7)]  # sensor noise, a few frames reused
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h), isColor=False)
    assert vw.isOpened()
    for i in range(int(round(duration * fps)) + 1):
        xy = CENTER + AMP * np.cos(2 * np.pi * (i / fps) / PERIOD)
        vw.write(render_led(to_pixel(xy, scale)[0], rng, sigma=2.0, size=(w, h), background=bank[i % len(bank)]))
    vw.release()


def fig21_raw(duration: float) -> dict:
    raw = load_raw(ROOT / "config/paper/fig21_moving_object.yaml")
    raw.pop("_source")
    raw["controller"]["estimator"]["objects"] = "kalman"
    raw["controller"]["estimator"]["kalman_noise_std"] = 0.001
    raw["controller"].pop("rate_hz")
    raw["loop"] = {"rate_hz": 500, "duration": duration}
    raw["record"] = {"enabled": False}
    return raw


@pytest.mark.slow
def test_rendered_video_drives_the_avoidance(tmp_path):
    """A 100 fps MJPG video of the LED sweeping past the arm, replayed on the controller's timeline
    (``pace: controller``, ``wait_s``: every frame at its time) through ``led_plane``: the arm is pushed as with the simulated camera
    (100 Hz, no latency) — within 3 mm of its path."""
    duration = 2.0
    write_video(tmp_path / "led.avi", 100.0, duration)
    raw = fig21_raw(duration)
    ref = copy.deepcopy(raw)
    ref["backend"]["camera"] = {"rate_hz": 100, "latency_s": 0.0, "noise": 0.0}
    cam = copy.deepcopy(raw)
    cam["backend"].pop("camera")
    cam["objects"] = {"source": {"kind": "camera", "capture": {"video": "led.avi", "pace": "controller", "wait_s": 2.0},
                                 "tracker": led_tracker_cfg(0.5)}}
    runs = {}
    for name, r in (("ref", ref), ("cam", cam)):
        tr = []
        s = Session(parse(r), fast=True, progress=False, record=False, base_dir=tmp_path,
                    observer=lambda st, ob, out, tr=tr: tr.append((st.t, *out.X3[:2])))
        assert s.run().exit_code == 0
        runs[name] = np.array(tr)
        if name == "cam":
            assert s.source.frames >= 0.9 * duration * 100 and s.source.fps == pytest.approx(100.0)
    a, b = runs["ref"], runs["cam"]
    n = min(len(a), len(b))
    push = np.max(np.linalg.norm(a[:n, 1:] - a[0, 1:], axis=1))
    dev = np.max(np.linalg.norm(b[:n, 1:] - a[:n, 1:], axis=1))
    print(f"video run: push {push * 1e3:.1f} mm, deviation from the simulated camera {dev * 1e3:.2f} mm")
    assert push > 0.03 and dev < 0.003, (push, dev)


# --- config errors: exit 2 with the key path, before anything moves -------------------------
def _cfg_file(tmp_path: Path, source: dict) -> Path:
    raw = fig21_raw(1.0)
    raw["backend"].pop("camera")
    raw["objects"] = {"source": source}
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


@pytest.mark.parametrize("source, path", [
    ({"kind": "lidar"}, "objects.source.kind"),
    ({"kind": "camera", "capture": {"video": "nope.avi"}, "tracker": led_tracker_cfg()},
     "objects.source.capture.video: file"),
    ({"kind": "camera", "capture": {"device": 57}, "tracker": led_tracker_cfg()},
     "objects.source.capture.device: cannot open camera 57"),
    ({"kind": "camera", "capture": {"images": "nowhere", "fps": 30}, "tracker": led_tracker_cfg()},
     "objects.source.capture.images: folder"),
    ({"kind": "camera", "capture": {"video": "x.avi"},
      "tracker": {"kind": "led_plane", "correspondences": corr(CORNERS[:3])}},
     "objects.source.tracker.correspondences: need at least 4"),
    ({"kind": "camera", "capture": {"video": "x.avi"},
      "tracker": {"kind": "led_plane", "correspondences": corr([(0.1 * i, 0.1 * i) for i in range(4)])}},
     "objects.source.tracker.correspondences: degenerate"),
    ({"kind": "camera", "capture": {"video": "x.avi"}, "tracker": {"kind": "blob"}}, "objects.source.tracker.kind"),
    ({"kind": "camera", "capture": {"video": "x.avi"}, "tracker": aruco_cfg(dictionary="DICT_9X9_1")},
     "objects.source.tracker.dictionary: unknown ArUco dictionary"),
    ({"kind": "udp", "points": ["led"], "port": 70000}, "objects.source.port: must be <= 65535"),
    ({"kind": "udp", "points": ["led"], "transform": {"rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 2]]}},
     "objects.source.transform.rotation: the rotation must be orthonormal"),
    ({"kind": "udp", "points": []}, "objects.source.points"),
])
def test_bad_sensor_config_exits_2_with_the_key_path(tmp_path, capsys, source, path):
    (tmp_path / "x.avi").write_bytes(b"")  # exists (the tracker is checked first)
    assert main(["run", str(_cfg_file(tmp_path, source)), "--fast", "--quiet", "--no-record"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"ncic: {path}"), err


def test_port_in_use_exits_2(tmp_path, capsys):
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        p = _cfg_file(tmp_path, {"kind": "udp", "points": ["led"], "port": s.getsockname()[1]})
        assert main(["check", str(p)]) == 2
        assert capsys.readouterr().err.strip().splitlines()[-1].startswith("ncic: objects.source.port: cannot bind")
    finally:
        s.close()


def test_live_source_needs_measured_mode_and_an_estimator(tmp_path, capsys):
    raw = fig21_raw(1.0)
    raw["backend"].pop("camera")
    raw["objects"] = {"source": {"kind": "udp", "points": ["led"], "port": 1}}
    raw["controller"]["estimator"]["objects"] = "exact"
    with pytest.raises(Exception, match=r"^controller\.estimator\.objects: 'exact' needs"):
        Session(parse(raw), fast=True, progress=False, record=False)
    raw["objects"]["world"] = [{"kind": "point", "name": "x", "position": [0, 0]}]
    with pytest.raises(Exception, match=r"^objects\.world\[0\]: a point object is simulated"):
        parse(raw)


def test_a_controller_paced_folder_waits_for_frame_0_even_when_the_worker_starts_late(tmp_path):
    """With ``wait_s`` the first tick waits for the frame due at its time, as every later tick does:
    a worker scheduled late (here held 0.3 s before it reads its first image) does not leave the
    run's start without the object (CI saw it: 0.3 s of controller time with no LED, under --fast)."""
    import threading

    from hal.objects.camera import CameraSource
    from hal.objects.config import parse_source

    rng = np.random.default_rng(5)
    d = tmp_path / "frames"
    d.mkdir()
    for i in range(3):
        cv2.imwrite(str(d / f"f{i:04d}.png"), render_led(to_pixel(CENTER, 0.5)[0], rng, size=(W // 2, H // 2)))
    cfg = parse_source({"kind": "camera", "capture": {"images": str(d), "fps": 100, "pace": "controller",
                                                      "wait_s": 2.0}, "tracker": led_tracker_cfg(0.5)})
    src = CameraSource(cfg)
    gate = threading.Event()
    frames = src._frames

    def late_frames():  # the real reader, after the scheduler let the worker run late
        gate.wait(0.3)
        yield from frames()

    src._frames = late_frames
    with src:
        src.activate()
        r0 = src.read(0.0)
        r1 = src.read(0.01)
    assert r0.valid.all() and r0.stamp == 0.0
    np.testing.assert_allclose(r0.positions[0, :2], CENTER, atol=2e-3)
    assert r1.valid.all() and r1.stamp == pytest.approx(0.01)
    assert src.error is None


@pytest.mark.slow
def test_camera_that_dies_mid_run_fades_and_is_on_events(tmp_path):
    """An image folder whose 51st file is corrupt: the worker dies at t = 0.5 s, the run goes on,
    the LED's force (it rests inside the sphere) fades out over object_timeout_s + fade_s and the
    failure is on /events — no fault, exit 0."""
    from ncic.logs.reader import scan

    rng = np.random.default_rng(4)
    d = tmp_path / "frames"
    d.mkdir()
    xy = CENTER  # 0.12 m from the end-effector: inside the 0.2 m sphere
    for i in range(50):
        cv2.imwrite(str(d / f"f{i:04d}.png"), render_led(to_pixel(xy, 0.5)[0], rng, size=(W // 2, H // 2)))
    (d / "f0050.png").write_bytes(b"not an image")
    raw = fig21_raw(1.5)
    raw["backend"].pop("camera")
    raw["objects"] = {"source": {"kind": "camera", "capture": {"images": "frames", "fps": 100, "pace": "controller",
                                                               "wait_s": 2.0}, "tracker": led_tracker_cfg(0.5)}}
    tr = []
    s = Session(parse(raw), fast=True, progress=False, record=True, out=tmp_path / "run.mcap", base_dir=tmp_path,
                observer=lambda st, ob, out: tr.append((st.t, float(np.linalg.norm(out.forces3[0])))))
    summary = s.run()
    assert summary.exit_code == 0 and summary.fault is None
    t, F = np.array(tr).T
    assert F[(t > 0.3) & (t < 0.5)].min() > 5.0
    assert np.all(F[t > 0.5 + 0.2 + 0.2 + 0.01] == 0.0)
    assert "cannot read" in (s.source.error or "")
    ev = [m for _, _, m in scan(tmp_path / "run.mcap").decoded("/events") if m["kind"] == "sensor"]
    assert any("stopped: OSError" in e["reason"] for e in ev)
