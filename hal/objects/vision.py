"""Image trackers of the camera source: the paper's LED on a plane, and ArUco markers in 3-D.

* :class:`PlaneHomography` — the task plane seen by a camera: ``w ~ H p`` maps a pixel
  ``p = (u, v, 1)`` to the plane point ``w = (x, y, 1)`` (``cv2.findHomography``, least squares
  over ≥ 4 correspondences, no three of them collinear in a minimal set). Degeneracy is judged
  on the normalised DLT system (Hartley): a unique H needs its 8th singular value to be a
  non-negligible fraction of the 1st.
* :class:`LedPlaneTracker` — the brightest blob: pixels ≥ ``threshold``; the connected component
  holding the brightest pixel; its centroid from the moments of ``I − threshold`` on the
  component (sub-pixel: a symmetric spot thresholded symmetrically has its intensity centroid
  at its centre); mapped through H to ``(x, y, plane_z)``.
* :class:`ArucoTracker` — ``cv2.aruco.ArucoDetector`` (OpenCV ≥ 4.7; sub-pixel corner
  refinement, then the corners as intersections of sub-pixel edge lines, :func:`refine_quad_edges`);
  each configured marker's centre in the camera frame from ``cv2.solvePnP``
  (``SOLVEPNP_IPPE_SQUARE``, corners in OpenCV's order), then ``x_w = T_cam→world x_c``.

OpenCV is the optional extra ``ncic[camera]``; :func:`cv2` imports it with a clear error.
"""

from __future__ import annotations

import numpy as np

from hal.objects.config import ArucoCfg, LedPlaneCfg


class CameraExtraMissingError(ImportError):
    pass


def cv2():
    """OpenCV, or an error naming the extra that provides it."""
    try:
        import cv2 as _cv2
    except ImportError as e:
        raise CameraExtraMissingError('objects.source.kind camera needs OpenCV: pip install "ncic[camera]" '
                                 f"(opencv-python-headless) — {e}") from None
    return _cv2


# --- plane homography -----------------------------------------------------------------------
class HomographyError(ValueError):
    pass


def _normalise(p: np.ndarray) -> np.ndarray:
    """Hartley: centroid to 0, mean distance √2."""
    c = p.mean(axis=0)
    d = np.mean(np.linalg.norm(p - c, axis=1))
    s = np.sqrt(2.0) / d if d > 0 else 1.0
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])


def dlt_conditioning(pixels: np.ndarray, world: np.ndarray) -> float:
    """σ₈/σ₁ of the normalised DLT matrix: ≈ 0 when H is not unique (collinear / repeated points)."""
    Tp, Tw = _normalise(pixels), _normalise(world)
    ph = (np.c_[pixels, np.ones(len(pixels))] @ Tp.T)
    wh = (np.c_[world, np.ones(len(world))] @ Tw.T)
    rows = []
    for (u, v, _), (x, y, _) in zip(ph, wh):
        rows.append([-u, -v, -1, 0, 0, 0, x * u, x * v, x])
        rows.append([0, 0, 0, -u, -v, -1, y * u, y * v, y])
    s = np.linalg.svd(np.asarray(rows), compute_uv=False)
    return float(s[7] / s[0]) if len(s) >= 8 else 0.0


class PlaneHomography:
    """Pixel → plane (x, y) by a homography fitted to correspondences."""

    def __init__(self, pixels, world, min_conditioning: float = 1e-6) -> None:
        px = np.asarray(pixels, dtype=float).reshape(-1, 2)
        wd = np.asarray(world, dtype=float).reshape(len(px), -1)[:, :2]
        if len(px) < 4:
            raise HomographyError(f"need at least 4 pixel-world correspondences, got {len(px)}")
        cond = dlt_conditioning(px, wd)
        if not cond > min_conditioning:
            raise HomographyError(f"degenerate correspondences (collinear or repeated points: DLT conditioning "
                                  f"{cond:.2g}); spread at least 4 points over the plane, no 3 in a line")
        H, _ = cv2().findHomography(px, wd, 0)
        if H is None or not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-300:
            raise HomographyError("cv2.findHomography found no homography for these correspondences")
        self.H = H / H[2, 2] if abs(H[2, 2]) > 1e-12 else H
        self.pixels, self.world = px, wd
        self.conditioning = cond

    def to_plane(self, pixels) -> np.ndarray:
        p = np.asarray(pixels, dtype=float).reshape(-1, 2)
        w = np.c_[p, np.ones(len(p))] @ self.H.T
        return w[:, :2] / w[:, 2:3]

    def to_pixel(self, world) -> np.ndarray:
        w = np.asarray(world, dtype=float).reshape(-1, 2)
        p = np.c_[w, np.ones(len(w))] @ np.linalg.inv(self.H).T
        return p[:, :2] / p[:, 2:3]

    def reprojection(self) -> dict[str, float]:
        """RMS and max residuals of the fit: on the plane [m] and in the image [px]."""
        dw = np.linalg.norm(self.to_plane(self.pixels) - self.world, axis=1)
        dp = np.linalg.norm(self.to_pixel(self.world) - self.pixels, axis=1)
        return {"rms_m": float(np.sqrt(np.mean(dw**2))), "max_m": float(dw.max()),
                "rms_px": float(np.sqrt(np.mean(dp**2))), "max_px": float(dp.max())}


# --- trackers -------------------------------------------------------------------------------
def _gray(img: np.ndarray) -> np.ndarray:
    if img.ndim == 3:
        return cv2().cvtColor(img, cv2().COLOR_BGR2GRAY)
    return img


class LedPlaneTracker:
    """The brightest blob's sub-pixel centroid, mapped to the task plane."""

    def __init__(self, cfg: LedPlaneCfg) -> None:
        self.cfg = cfg
        self.homography = PlaneHomography([c.pixel for c in cfg.correspondences],
                                          [c.world for c in cfg.correspondences])
        self.n = 1

    def centroid(self, img: np.ndarray) -> np.ndarray | None:
        """The blob's intensity centroid [px], or None if no blob."""
        c = cv2()
        g = _gray(img)
        thr = self.cfg.threshold
        _, peak, _, at = c.minMaxLoc(g)
        if peak < thr:
            return None
        mask = (g >= thr).astype(np.uint8)
        _, labels, stats, _ = c.connectedComponentsWithStats(mask, connectivity=8)
        lab = labels[at[1], at[0]]
        area = stats[lab, c.CC_STAT_AREA]
        if area < self.cfg.min_area_px or (self.cfg.max_area_px is not None and area > self.cfg.max_area_px):
            return None
        x0, y0, w, h = (int(stats[lab, k]) for k in (c.CC_STAT_LEFT, c.CC_STAT_TOP, c.CC_STAT_WIDTH,
                                                     c.CC_STAT_HEIGHT))
        roi = g[y0:y0 + h, x0:x0 + w].astype(np.float64) - thr
        roi[labels[y0:y0 + h, x0:x0 + w] != lab] = 0.0
        m = c.moments(roi, binaryImage=False)
        if m["m00"] <= 0:
            return None
        return np.array([x0 + m["m10"] / m["m00"], y0 + m["m01"] / m["m00"]])

    def __call__(self, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = self.centroid(img)
        if p is None:
            return np.zeros((1, 3)), np.zeros(1, dtype=bool)
        xy = self.homography.to_plane(p)[0]
        return np.array([[xy[0], xy[1], self.cfg.plane_z]]), np.ones(1, dtype=bool)


def refine_quad_edges(gray: np.ndarray, quad: np.ndarray, half_width: float = 3.0, samples: int = 24
                      ) -> np.ndarray:
    """Corners of a dark quadrilateral on a bright surround, as intersections of its four sides,
    each side a total-least-squares line through sub-pixel edge points.

    Along each side (its middle 70 %, away from the corners) the image is sampled on normals of
    ±``half_width`` px; the edge is the centroid of the (falling) gradient along the normal, which
    is the edge itself for any symmetric blur (optics, pixel area, interpolation). A side is
    straight under perspective, so the fitted lines meet at the true corners; ``cv2.cornerSubPix``
    on an area-sampled marker corner instead settles about 0.1 px inside it (a 2 mm depth bias
    for a 0.12 m marker at 1 m, f = 900 px).
    """
    c = cv2()
    q = np.asarray(quad, dtype=np.float64).reshape(4, 2)
    g = gray.astype(np.float32)
    steps = np.arange(-half_width, half_width + 1e-9, 0.25)
    lines = []
    for i in range(4):
        a, b = q[i], q[(i + 1) % 4]
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([-d[1], d[0]])
        if np.dot(q.mean(axis=0) - a, n) < 0:
            n = -n  # the normal points into the quad (bright -> dark along +n)
        f = np.linspace(0.15, 0.85, samples)
        base = a[None, :] + f[:, None] * (b - a)[None, :]
        pts = base[:, None, :] + steps[None, :, None] * n[None, None, :]
        mx, my = pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32)
        prof = c.remap(g, mx, my, c.INTER_LINEAR, borderMode=c.BORDER_REPLICATE).astype(np.float64)
        grad = np.clip(-np.gradient(prof, axis=1), 0.0, None)  # dark inside: intensity falls along +n
        s_edge = (grad @ steps) / np.maximum(grad.sum(axis=1), 1e-12)  # the gradient's centroid
        edge = base + s_edge[:, None] * n[None, :]
        m = edge.mean(axis=0)
        _, _, vt = np.linalg.svd(edge - m)
        lines.append((m, vt[0]))
    out = np.zeros((4, 2))
    for i in range(4):  # corner i is where side i-1 meets side i
        (p1, d1), (p2, d2) = lines[i - 1], lines[i]
        A = np.column_stack([d1, -d2])
        if abs(np.linalg.det(A)) < 1e-9:
            return q
        s_, _ = np.linalg.solve(A, p2 - p1)
        out[i] = p1 + s_ * d1
    return out if np.all(np.abs(out - q) < 2.0) else q  # a refinement that moves a corner 2 px is not one


def aruco_dictionary(name: str):
    a = cv2().aruco
    code = getattr(a, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        names = sorted(k for k in dir(a) if k.startswith("DICT_"))
        raise ValueError(f"unknown ArUco dictionary {name!r}; e.g. {', '.join(names[:6])}, ...")
    return a.getPredefinedDictionary(code)


class ArucoTracker:
    """Each configured marker's centre in the world, from one image."""

    def __init__(self, cfg: ArucoCfg) -> None:
        c = cv2()
        if not hasattr(c, "aruco") or not hasattr(c.aruco, "ArucoDetector"):
            raise CameraExtraMissingError("the aruco tracker needs OpenCV >= 4.7 (cv2.aruco.ArucoDetector)")
        self.cfg = cfg
        self.dictionary = aruco_dictionary(cfg.dictionary)
        params = c.aruco.DetectorParameters()
        params.cornerRefinementMethod = c.aruco.CORNER_REFINE_SUBPIX
        self.detector = c.aruco.ArucoDetector(self.dictionary, params)
        self.K = cfg.camera_matrix()
        self.dist = np.asarray(cfg.distortion, dtype=float) if cfg.distortion else np.zeros(5)
        self.T = cfg.extrinsics.as_matrix()
        s = cfg.marker_size / 2.0
        # marker corners in its own frame, OpenCV's order (top-left, top-right, bottom-right, bottom-left)
        self.corners3 = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]], dtype=np.float64)
        self.slot = {m.id: k for k, m in enumerate(cfg.markers)}
        self.n = len(cfg.markers)

    def camera_positions(self, img: np.ndarray) -> dict[int, np.ndarray]:
        """Marker id → its centre in the camera frame [m]."""
        c = cv2()
        gray = _gray(img)
        corners, ids, _ = self.detector.detectMarkers(gray)
        out: dict[int, np.ndarray] = {}
        if ids is None:
            return out
        for cr, i in zip(corners, ids.ravel()):
            if int(i) not in self.slot:
                continue
            quad = refine_quad_edges(gray, cr.reshape(4, 2))
            ok, _rvec, tvec = c.solvePnP(self.corners3, quad, self.K, self.dist,
                                         flags=c.SOLVEPNP_IPPE_SQUARE)
            if ok:
                out[int(i)] = tvec.ravel()
        return out

    def __call__(self, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = np.zeros((self.n, 3))
        valid = np.zeros(self.n, dtype=bool)
        for i, pc in self.camera_positions(img).items():
            k = self.slot[i]
            pos[k] = self.T[:3, :3] @ pc + self.T[:3, 3]
            valid[k] = True
        return pos, valid


def make_tracker(cfg) -> LedPlaneTracker | ArucoTracker:
    return LedPlaneTracker(cfg) if cfg.kind == "led_plane" else ArucoTracker(cfg)
