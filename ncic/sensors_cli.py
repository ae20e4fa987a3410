"""``ncic sensors``: check an object source, calibrate a camera's task plane.

* ``ncic sensors check CONFIG [--seconds S] [--set K=V]`` opens ``objects.source`` of a run
  config (the same checks as ``ncic run``: bad config → exit 2 with the key path), reads it for S
  seconds and prints the positions, the frame rate, the latency and the dropouts; exit 1 if no
  frame arrived.
* ``ncic sensors calibrate-plane YAML`` fits the pixel → plane homography of the ``led_plane``
  tracker to the correspondences in YAML (a file with ``correspondences:``, or a run config with
  ``objects.source.tracker.correspondences``) and prints H and the reprojection errors.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import yaml

from ncic.config import ConfigError, load_config
from ncic.report import reporter


def _fmt_ms(stats: dict, key: str) -> str:
    v = stats.get(key)
    return "-" if v is None else f"{v * 1e3:.1f} ms"


def cmd_sensors_check(args) -> int:
    from hal.objects import open_source
    from hal.objects.config import source_config

    cfg, _ = load_config(args.config, args.set or [])
    source_cfg = source_config(cfg)
    if source_cfg.kind == "simulated":
        reporter.out("# objects.source.kind simulated: the backend's simulated camera sees objects.world "
                     "(backend.camera); nothing to open — `ncic check` validates it")
        return 0
    if not args.seconds > 0:
        raise ConfigError("--seconds: must be > 0")
    src = open_source(cfg, None, False, Path(args.config).resolve().parent, warn=reporter.warn)
    reporter.out(f"# ncic sensors check: {src.describe()} — {args.seconds:g} s")
    t0 = time.monotonic()
    try:
        src.activate()
        next_print = 0.5
        while True:
            t = time.monotonic() - t0
            if t >= args.seconds:
                break
            r = src.read(t)
            for kind, msg, _ in src.pop_events():
                reporter.out(f"  event ({kind}): {msg}")
            if t >= next_print:
                next_print += 0.5
                pts = ", ".join(f"{n} ({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f})" if v else f"{n} —"
                                for n, p, v in zip(src.names, r.positions, r.valid))
                age = f"age {1e3 * (t - r.stamp):6.1f} ms" if src.frames else "no frame yet"
                reporter.out(f"  t={t:6.2f} s  {pts}  {age}")
            time.sleep(0.01)
        stats = src.stats()
    finally:
        src.close()
    reporter.out("# stats")
    reporter.out(f"  frames      {stats['frames']} ({stats['frames'] / args.seconds:.1f} Hz)")
    reporter.out(f"  latency     p50 {_fmt_ms(stats, 'latency_p50_s')}, p95 {_fmt_ms(stats, 'latency_p95_s')}, "
                 f"max {_fmt_ms(stats, 'latency_max_s')}  (receive − capture)")
    if src.kind == "udp":
        reporter.out(f"  dropouts    lost {stats['lost']}, out of order {stats['out_of_order']}, "
                     f"duplicates {stats['duplicate']}, malformed {stats['malformed']}, "
                     f"wrong frame {stats['wrong_frame']}, unknown objects {stats['unknown_objects']}")
        if stats["malformed"] and getattr(src, "last_error", None):
            reporter.out(f"  last error  {src.last_error}")
    else:
        reporter.out(f"  dropouts    failed grabs {stats.get('read_failures', 0)}")
    if stats.get("error"):
        reporter.out(f"  worker      stopped: {stats['error']}")
    if not stats["frames"]:
        reporter.err("ncic: sensors check: no frame received")
        return 1
    return 0


def _correspondences(path: str) -> tuple[list, str]:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: file not found")
    try:
        raw = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"{p}: not valid YAML ({e})") from None
    if isinstance(raw, dict) and "correspondences" in raw:
        return raw["correspondences"], "correspondences"
    try:
        return raw["objects"]["source"]["tracker"]["correspondences"], "objects.source.tracker.correspondences"
    except (KeyError, TypeError):
        raise ConfigError(f"{p}: no 'correspondences:' (nor objects.source.tracker.correspondences)") from None


def cmd_calibrate_plane(args) -> int:
    from pydantic import TypeAdapter, ValidationError

    from hal.objects.config import Correspondence
    from hal.objects.vision import HomographyError, PlaneHomography
    from ncic.config import validation_to_config_error

    items, key = _correspondences(args.yaml)
    try:
        correspondences = TypeAdapter(list[Correspondence]).validate_python(items)
    except ValidationError as e:
        raise validation_to_config_error(e, prefix=key) from None
    try:
        homography = PlaneHomography([c.pixel for c in correspondences], [c.world for c in correspondences])
    except HomographyError as e:
        raise ConfigError(f"{key}: {e}") from None
    err = homography.reprojection()
    np.set_printoptions(precision=6, suppress=False)
    reporter.out(f"# plane homography from {len(correspondences)} correspondences (pixel -> world x, y); "
                 f"DLT conditioning {homography.conditioning:.3g}")
    reporter.out("H:")
    for row in homography.H:
        reporter.out("  [" + ", ".join(f"{x: .9g}" for x in row) + "]")
    reporter.out("# residuals per correspondence")
    w = homography.to_plane(homography.pixels)
    pixels = homography.to_pixel(homography.world)
    for i, c in enumerate(correspondences):
        reporter.out(f"  [{i}] pixel ({c.pixel[0]:.2f}, {c.pixel[1]:.2f}) -> world ({w[i, 0]:.5f}, {w[i, 1]:.5f}); "
                     f"error {1e3 * np.linalg.norm(w[i] - homography.world[i]):.3f} mm, "
                     f"{np.linalg.norm(pixels[i] - homography.pixels[i]):.3f} px")
    reporter.out(f"# reprojection error  RMS {1e3 * err['rms_m']:.3f} mm (max {1e3 * err['max_m']:.3f} mm); "
                 f"RMS {err['rms_px']:.3f} px (max {err['max_px']:.3f} px)")
    if len(correspondences) == 4:
        reporter.out("# 4 correspondences fit exactly (zero residual): add more to see the calibration's error")
    return 0


def register_sensors_commands(sub) -> None:
    """Add ``ncic sensors check`` and ``ncic sensors calibrate-plane``."""
    p = sub.add_parser("sensors", help="object sources: check a sensor, calibrate a camera's plane")
    commands = p.add_subparsers(dest="sensors_command", required=True, parser_class=type(p))
    c = commands.add_parser("check", help="open objects.source, print rate, latency, dropouts and positions")
    c.add_argument("config", help="YAML run configuration")
    c.add_argument("--seconds", type=float, default=5.0, help="how long to read (default 5)")
    c.add_argument("--set", action="append", metavar="KEY.PATH=VALUE", help="override a config value")
    c.set_defaults(func=cmd_sensors_check)
    k = commands.add_parser("calibrate-plane", help="homography from pixel-world correspondences + reprojection error")
    k.add_argument("yaml", help="YAML with correspondences: [{pixel: [u, v], world: [x, y]}, ...] (or a run config)")
    k.set_defaults(func=cmd_calibrate_plane)
