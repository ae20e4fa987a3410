"""``objects.source.kind: camera``: an OpenCV capture and a tracker in a worker thread.

Capture from a device index (``cv2.VideoCapture(i)``; the frame is stamped with the wall clock
right after ``grab()``, minus the configured ``latency_s``), a video file or an image folder
(sorted). A file is played either in real time (``pace: realtime``: frame i is due at
activation + i/fps, stamped then) or on the controller's timeline (``pace: controller``: frame
i *is* controller time t₀ + i/fps; the worker runs at most 50 ms ahead of the controller
and the tick takes the newest frame processed so far — or, with ``wait_s`` > 0, waits up to that
long for the frame due at its time, so that a lockstep ``--fast`` replay sees every frame).
The tracker (``led_plane`` or ``aruco``, :mod:`hal.objects.vision`) turns each image into
world positions; the newest complete frame is what :meth:`read` returns.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from hal.objects.base import ObjectSource
from hal.objects.config import CameraSourceCfg, parse_tracker
from hal.objects.registry import SourceContext, register_source, world_planes

_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


class CameraSource(ObjectSource):
    kind = "camera"

    def __init__(self, cfg: CameraSourceCfg, planes: tuple = (), base_dir: Path | None = None) -> None:
        self.cfg = cfg
        self.tracker_cfg = parse_tracker(cfg.tracker)
        names = [cfg.name] if self.tracker_cfg.kind == "led_plane" else [m.name for m in self.tracker_cfg.markers]
        super().__init__(names, planes, cfg.rate_hz or cfg.capture.fps, cfg.stale_s)
        self.base_dir = base_dir
        self.tracker = None
        self.cap = None
        self.files: list[Path] = []
        self.fps: float | None = cfg.capture.fps
        self.read_failures = 0
        self.lookahead_s = 0.05
        self.sync_wait_s = cfg.capture.wait_s
        self._t_ctrl0: float | None = None

    def _path(self, p: str) -> Path:
        q = Path(p).expanduser()
        if not q.is_absolute() and self.base_dir is not None and not q.exists():
            q = self.base_dir / q
        return q

    def _on_configure(self) -> None:
        from hal.errors import ConfigError
        from hal.objects.vision import CameraExtraMissingError, HomographyError, cv2, make_tracker

        cap_cfg = self.cfg.capture
        try:
            c = cv2()
        except CameraExtraMissingError as e:
            raise ConfigError(f"objects.source.kind: {e}") from None
        try:
            self.tracker = make_tracker(self.tracker_cfg)
        except HomographyError as e:
            raise ConfigError(f"objects.source.tracker.correspondences: {e}") from None
        except ValueError as e:
            raise ConfigError(f"objects.source.tracker.dictionary: {e}") from None
        except CameraExtraMissingError as e:
            raise ConfigError(f"objects.source.tracker.kind: {e}") from None
        if cap_cfg.images is not None:
            d = self._path(cap_cfg.images)
            if not d.is_dir():
                raise ConfigError(f"objects.source.capture.images: folder {str(d)!r} not found")
            self.files = sorted(p for p in d.iterdir() if p.suffix.lower() in _IMAGE_EXT)
            if not self.files:
                raise ConfigError(f"objects.source.capture.images: no images ({', '.join(_IMAGE_EXT)}) in {str(d)!r}")
            return
        if cap_cfg.video is not None:
            f = self._path(cap_cfg.video)
            if not f.is_file():
                raise ConfigError(f"objects.source.capture.video: file {str(f)!r} not found")
            cap = c.VideoCapture(str(f))
            if not cap.isOpened():
                raise ConfigError(f"objects.source.capture.video: OpenCV cannot open {str(f)!r}")
            if self.fps is None:
                fps = cap.get(c.CAP_PROP_FPS)
                if not (fps and np.isfinite(fps) and fps > 0):
                    cap.release()
                    raise ConfigError("objects.source.capture.fps: the video does not state its frame rate; give it")
                self.fps = float(fps)
                self.rate_hz = self.cfg.rate_hz or self.fps
        else:
            cap = c.VideoCapture(cap_cfg.device)
            if not cap.isOpened():
                raise ConfigError(f"objects.source.capture.device: cannot open camera {cap_cfg.device}")
            if cap_cfg.width:
                cap.set(c.CAP_PROP_FRAME_WIDTH, cap_cfg.width)
            if cap_cfg.height:
                cap.set(c.CAP_PROP_FRAME_HEIGHT, cap_cfg.height)
            if cap_cfg.fps:
                cap.set(c.CAP_PROP_FPS, cap_cfg.fps)
        self.cap = cap

    def _on_close(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None

    def describe(self) -> str:
        c = self.cfg.capture
        what = (f"device {c.device}" if c.device is not None else f"video {c.video}" if c.video else
                f"images {c.images} ({len(self.files)})")
        return f"camera {what}, tracker {self.tracker_cfg.kind}, points {', '.join(self.names)}"

    def read(self, t: float):
        if self._t_ctrl0 is None:
            self._t_ctrl0 = t  # a controller-paced file starts at the first tick
            if self.cfg.capture.pace == "controller":
                with self._cond:  # frame 0 is due now: the first read waits for it, as every later one
                    # does for its own (else a worker scheduled late leaves the start without frames);
                    # a worker that already died has nothing to wait for
                    if self._thread is not None and self._thread.is_alive():
                        self.expected_next = t
        return super().read(t)

    # --- the worker -----------------------------------------------------------------------
    def _frames(self):
        """(index, image) in order; None image at the end of a file."""
        capture = self.cfg.capture
        from hal.objects.vision import cv2

        c = cv2()
        i = 0
        while True:
            if self.files:
                k = i % len(self.files) if capture.loop else i
                if k >= len(self.files):
                    return
                img = c.imread(str(self.files[k]), c.IMREAD_UNCHANGED)
                if img is None:
                    raise OSError(f"cannot read {self.files[k]}")
            else:
                ok, img = self.cap.read()
                if not ok:
                    if capture.loop and capture.video is not None:
                        self.cap.set(c.CAP_PROP_POS_FRAMES, 0)
                        ok, img = self.cap.read()
                    if not ok:
                        return
            yield i, img
            i += 1

    def _run(self) -> None:
        capture = self.cfg.capture
        if capture.device is not None:
            self._run_device()
            return
        wall0 = time.time()
        while self._t_ctrl0 is None and not self._stop.is_set():  # controller-paced: wait for the first tick
            if capture.pace == "realtime":
                break
            self._stop.wait(0.001)
        for i, img in self._frames():
            if self._stop.is_set():
                return
            rel = i / self.fps
            if capture.pace == "controller":
                stamp = self._t_ctrl0 + rel
                self.expected_next = stamp
                if not self.wait_for_controller(stamp, self.lookahead_s):
                    return
                pos, valid = self.tracker(img)
                self.publish(pos, valid, time.time(), stamp=stamp)
            else:
                due = wall0 + rel
                while not self._stop.is_set() and time.time() < due:
                    self._stop.wait(min(due - time.time(), 0.05))
                pos, valid = self.tracker(img)
                self.publish(pos, valid, due - self.cfg.latency_s)
        self.event("sensor", f"end of {'video' if capture.video else 'image folder'} after {self.frames} frames",
                   frames=self.frames)

    def _run_device(self) -> None:
        failures = 0
        while not self._stop.is_set():
            if not self.cap.grab():
                failures += 1
                self.read_failures += 1
                if failures > 50:
                    raise OSError(f"camera {self.cfg.capture.device}: no frame in 50 grabs")
                time.sleep(0.01)
                continue
            stamp = time.time() - self.cfg.latency_s
            ok, img = self.cap.retrieve()
            if not ok:
                continue
            failures = 0
            pos, valid = self.tracker(img)
            self.publish(pos, valid, stamp)

    def _extra_stats(self) -> dict[str, Any]:
        return {"read_failures": self.read_failures, "fps": self.fps}


@register_source("camera")
def _make(ctx: SourceContext) -> CameraSource:
    base = Path(ctx.base_dir) if ctx.base_dir is not None else None
    return CameraSource(ctx.cfg, world_planes(ctx.run_config), base)
