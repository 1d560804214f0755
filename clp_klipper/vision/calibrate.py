"""Calibration of the head camera: the board, intrinsics, the printed target and T_CN, the check.

Pure functions: they take images and numbers and return numbers and images;
the `clp calibrate` command (commands/calibrate.py) does the file I/O.

Frames as in camera.py: B bed (G-code frame), N nozzle (bed axes, origin at
the tip), C camera (OpenCV). With the nozzle at n, T_NB = translation by -n and
T_CB = T_CN . T_NB. A point p of the printed target (bed frame) is therefore the
point p - n of the nozzle frame, so every view adds fixed, known points of the
nozzle frame: all views together are one PnP problem for T_CN.
"""
from __future__ import annotations

import json
import math
import struct
import zlib
from dataclasses import asdict, dataclass, field
from typing import Iterable, Sequence

import cv2
import numpy as np

from ..errors import CalibrationError
from .camera import CameraModel, Pose, look_down_T_CN

# ======================================================================
# Boards for the intrinsics (printed on paper)
# ======================================================================

DICTIONARIES = {"4x4_50": cv2.aruco.DICT_4X4_50, "4x4_100": cv2.aruco.DICT_4X4_100,
                "5x5_100": cv2.aruco.DICT_5X5_100, "6x6_250": cv2.aruco.DICT_6X6_250}


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board: `cols` x `rows` squares of `square_mm`.

    checker: the inner corners ((cols-1) x (rows-1)) are the features; the
    whole board must be in view. charuco: ArUco markers in the white squares
    name every corner, so a partly visible board still counts (better close up).
    """

    kind: str = "checker"          # "checker" | "charuco"
    cols: int = 10
    rows: int = 7
    square_mm: float = 6.0
    marker_mm: float = 4.5         # charuco only
    dictionary: str = "4x4_50"     # charuco only

    def __post_init__(self):
        if self.kind not in ("checker", "charuco"):
            raise CalibrationError(f"board type {self.kind!r} unknown: use checker or charuco")
        if self.cols < 3 or self.rows < 3 or self.cols > 40 or self.rows > 40:
            raise CalibrationError(f"board needs 3..40 squares each way, got {self.cols}x{self.rows}")
        if not 0.5 <= self.square_mm <= 200:
            raise CalibrationError(f"square size {self.square_mm} mm out of range (0.5..200)")
        if self.kind == "charuco":
            if not 0 < self.marker_mm < self.square_mm:
                raise CalibrationError("charuco marker size must be smaller than the square size")
            if self.dictionary not in DICTIONARIES:
                raise CalibrationError(f"dictionary {self.dictionary!r} unknown: use one of {', '.join(DICTIONARIES)}")
            if self.cols * self.rows // 2 > cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary]).bytesList.shape[0]:
                raise CalibrationError(f"dictionary {self.dictionary} has too few markers for {self.cols}x{self.rows} squares")

    @property
    def inner(self) -> tuple[int, int]:
        return self.cols - 1, self.rows - 1

    @property
    def size_mm(self) -> tuple[float, float]:
        return self.cols * self.square_mm, self.rows * self.square_mm

    def charuco(self):
        d = cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary])
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_mm, self.marker_mm, d)

    def corner_points(self) -> np.ndarray:
        """Inner corners in board mm (z = 0), in the order the detector returns them."""
        if self.kind == "charuco":
            return np.asarray(self.charuco().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
        c, r = self.inner
        g = np.mgrid[0:c, 0:r].T.reshape(-1, 2) + 1.0
        return np.column_stack([g * self.square_mm, np.zeros(len(g))])


def board_image(spec: BoardSpec, px_per_square: int) -> np.ndarray:
    """The board as a grayscale image (0 black, 255 white), with a white quiet zone of one square."""
    s = int(px_per_square)
    if s < 8:
        raise CalibrationError("board rendering needs at least 8 px per square (raise --dpi)")
    w, h = spec.cols * s, spec.rows * s
    if spec.kind == "charuco":
        img = spec.charuco().generateImage((w, h), marginSize=0, borderBits=1)
    else:
        yy, xx = np.mgrid[0:spec.rows, 0:spec.cols]
        cells = np.where((xx + yy) % 2 == 0, 0, 255).astype(np.uint8)
        img = np.kron(cells, np.ones((s, s), dtype=np.uint8))
    return cv2.copyMakeBorder(img, s, s, s, s, cv2.BORDER_CONSTANT, value=255)


def board_dpi_square(square_mm: float, dpi: float) -> tuple[int, float]:
    """Pixels per square at about `dpi`, and the exact DPI that makes the square true to size."""
    px = max(8, int(round(square_mm / 25.4 * dpi)))
    return px, px * 25.4 / square_mm


def png_bytes(gray: np.ndarray, dpi: float) -> bytes:
    """8-bit grayscale PNG with a pHYs chunk, so image viewers print it at true scale."""
    g = np.ascontiguousarray(gray, dtype=np.uint8)
    h, w = g.shape

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    raw = b"".join(b"\x00" + g[y].tobytes() for y in range(h))
    ppm = int(round(dpi / 0.0254))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
            + chunk(b"pHYs", struct.pack(">IIB", ppm, ppm, 1)) + chunk(b"IDAT", zlib.compress(raw, 6))
            + chunk(b"IEND", b""))


PAGES_MM = {"a4": (210.0, 297.0), "letter": (215.9, 279.4), "a3": (297.0, 420.0)}


def page_size(width_mm: float, height_mm: float, page: str) -> tuple[float, float]:
    """The page (mm, landscape when the board is wider than tall); refuses a board that does not fit."""
    pw, ph = PAGES_MM[page]
    if width_mm > height_mm:
        pw, ph = max(pw, ph), min(pw, ph)
    if width_mm > pw - 10 or height_mm > ph - 10:
        raise CalibrationError(f"a {width_mm:.0f}x{height_mm:.0f} mm board does not fit on {page} paper: use fewer or smaller squares, or --page a3")
    return pw, ph


def pdf_bytes(gray: np.ndarray, width_mm: float, height_mm: float, page: str = "a4", caption: str = "") -> bytes:
    """A one-page PDF with the image placed at exactly width_mm x height_mm, centred.

    Landscape is chosen when the image only fits that way. Hand-rolled (no
    dependency): one Flate-compressed DeviceGray image XObject and a caption.
    """
    pw, ph = page_size(width_mm, height_mm, page)
    pt = 72.0 / 25.4
    g = np.ascontiguousarray(gray, dtype=np.uint8)
    h, w = g.shape
    img = zlib.compress(g.tobytes(), 6)
    x0, y0 = (pw - width_mm) / 2 * pt, (ph - height_mm) / 2 * pt
    text = caption.replace("\\", "\\\\").replace("(", "\\(").replace(")", "\\)")
    content = (f"q {width_mm * pt:.4f} 0 0 {height_mm * pt:.4f} {x0:.4f} {y0:.4f} cm /Im0 Do Q\n"
               f"BT /F1 9 Tf {x0:.2f} {max(12.0, y0 - 20):.2f} Td ({text}) Tj ET\n").encode("latin-1", "replace")
    objs = [
        b"<< /Type /Catalog /Pages 2 0 R >>",
        b"<< /Type /Pages /Kids [3 0 R] /Count 1 >>",
        (f"<< /Type /Page /Parent 2 0 R /MediaBox [0 0 {pw * pt:.4f} {ph * pt:.4f}] "
         f"/Resources << /XObject << /Im0 4 0 R >> /Font << /F1 6 0 R >> >> /Contents 5 0 R >>").encode(),
        (f"<< /Type /XObject /Subtype /Image /Width {w} /Height {h} /ColorSpace /DeviceGray "
         f"/BitsPerComponent 8 /Interpolate false /Filter /FlateDecode /Length {len(img)} >>\nstream\n").encode() + img + b"\nendstream",
        f"<< /Length {len(content)} >>\nstream\n".encode() + content + b"endstream",
        b"<< /Type /Font /Subtype /Type1 /BaseFont /Helvetica >>",
    ]
    out = bytearray(b"%PDF-1.4\n%\xe2\xe3\xcf\xd3\n")
    offsets = []
    for i, body in enumerate(objs, 1):
        offsets.append(len(out))
        out += f"{i} 0 obj\n".encode() + body + b"\nendobj\n"
    xref = len(out)
    out += f"xref\n0 {len(objs) + 1}\n0000000000 65535 f \n".encode()
    out += b"".join(f"{o:010d} 00000 n \n".encode() for o in offsets)
    out += f"trailer\n<< /Size {len(objs) + 1} /Root 1 0 R >>\nstartxref\n{xref}\n%%EOF\n".encode()
    return bytes(out)


# ======================================================================
# Intrinsics
# ======================================================================

@dataclass
class BoardView:
    name: str
    image_points: np.ndarray | None = None   # (N, 2)
    object_points: np.ndarray | None = None  # (N, 3)
    reason: str = ""                         # why it was not used
    error_px: float | None = None            # RMS reprojection error of this view
    tilt_deg: float | None = None            # board normal vs optical axis
    normal: np.ndarray | None = None         # board normal in the camera frame


@dataclass
class IntrinsicsResult:
    image_size: tuple[int, int]
    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray
    rms_px: float
    views: list[BoardView]
    coverage: float                          # fraction of the image the boards' corners covered
    std_intrinsics: np.ndarray               # 1-sigma of fx, fy, cx, cy (px)
    dropped: list[str] = field(default_factory=list)
    corner_noise_px: float = float("nan")   # corner location noise measured without a model

    @property
    def used(self) -> list[BoardView]:
        return [v for v in self.views if v.image_points is not None and not v.reason]

    def summary(self) -> dict:
        K = self.camera_matrix
        return {
            "image_size": list(self.image_size), "rms_px": round(self.rms_px, 4),
            "fx": round(K[0, 0], 3), "fy": round(K[1, 1], 3), "cx": round(K[0, 2], 3), "cy": round(K[1, 2], 3),
            "fx_std_px": round(float(self.std_intrinsics[0]), 3), "cx_std_px": round(float(self.std_intrinsics[2]), 3),
            "dist_coeffs": [round(float(v), 6) for v in self.dist_coeffs.ravel()],
            "coverage": round(self.coverage, 3), "corner_noise_px": round(self.corner_noise_px, 4), "views_used": len(self.used), "views_total": len(self.views),
            "dropped": self.dropped,
            "per_view": [{"image": v.name, "error_px": None if v.error_px is None else round(v.error_px, 4),
                          "tilt_deg": None if v.tilt_deg is None else round(v.tilt_deg, 1), "reason": v.reason}
                         for v in self.views],
        }


def _gray(image: np.ndarray) -> np.ndarray:
    if image is None or not hasattr(image, "ndim") or image.size == 0:
        raise CalibrationError("empty image")
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    return image if image.dtype == np.uint8 else cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def find_board(image: np.ndarray, spec: BoardSpec) -> tuple[np.ndarray, np.ndarray] | None:
    """Corners of the board in one image: (image_points (N,2), object_points (N,3)), or None."""
    gray = _gray(image)
    if float(gray.std()) < 2.0:   # blank frame: skip the slow search
        return None
    if spec.kind == "charuco":
        det = cv2.aruco.CharucoDetector(spec.charuco())
        corners, ids, _, _ = det.detectBoard(gray)
        if corners is None or ids is None or len(ids) < 8:
            return None
        obj, img = spec.charuco().matchImagePoints(corners, ids)
        obj, img = obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64)
        # collinear corners cannot constrain a homography
        if np.linalg.matrix_rank(obj[:, :2] - obj[:, :2].mean(0), tol=1e-6) < 2:
            return None
        return img, obj
    pattern = spec.inner
    # fast check first; then without it (it rejects strongly tilted boards) but without the
    # adaptive threshold, which can take seconds on a frame where the board is not found; then SB
    ok, corners = False, None
    for flags in (cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK, 0):
        ok, corners = cv2.findChessboardCorners(gray, pattern, flags=flags)
        if ok:
            break
    if ok:
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 60, 1e-3)
        # the search window is bounded by the corner spacing so it never reaches a neighbour
        c = corners.reshape(-1, 2)
        spacing = float(np.median(np.linalg.norm(np.diff(c.reshape(pattern[1], pattern[0], 2), axis=1), axis=2)))
        win = int(max(2, min(11, spacing * 0.3)))
        corners = cv2.cornerSubPix(gray, corners, (win, win), (-1, -1), crit)
    else:
        ok, corners = cv2.findChessboardCornersSB(gray, pattern, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not ok:
            return None
    return corners.reshape(-1, 2).astype(np.float64), spec.corner_points()


def _coverage(views: Sequence[BoardView], size: tuple[int, int]) -> float:
    w, h = size
    sc = 200.0 / max(w, h)  # a ~200 px wide mask is plenty for a fraction
    mask = np.zeros((max(1, math.ceil(h * sc)), max(1, math.ceil(w * sc))), np.uint8)
    for v in views:
        hull = cv2.convexHull((v.image_points * sc).astype(np.float32)).astype(np.int32)
        cv2.fillConvexPoly(mask, hull, 1)
    return float(mask.mean())


def calibrate_intrinsics(images: Sequence[tuple[str, np.ndarray | None]], spec: BoardSpec, *,
                         min_views: int = 10, max_rms: float = 1.0, min_coverage: float = 0.25,
                         max_rel_std: float = 0.01, fix_k3: bool = True) -> IntrinsicsResult:
    """cv2.calibrateCamera over the images where the board is found; refuses a clearly bad result.

    `images` are (name, image) pairs; an image of None is reported unreadable.
    Refusals (CalibrationError, with the reason): images of different sizes,
    fewer than `min_views` boards found, RMS > `max_rms` px, corners covering
    less than `min_coverage` of the image, or fx/cx poorly determined
    (1-sigma above `max_rel_std` of the value: the views lack tilt or variety).
    """
    if not images:
        raise CalibrationError("no images given")
    sizes = {}
    views: list[BoardView] = []
    for name, img in images:
        if img is None:
            views.append(BoardView(name, reason="unreadable image"))
            continue
        sizes.setdefault((img.shape[1], img.shape[0]), []).append(name)
        views.append(BoardView(name))
    if len(sizes) > 1:
        desc = ", ".join(f"{w}x{h} ({len(n)}: {n[0]}{'...' if len(n) > 1 else ''})" for (w, h), n in sizes.items())
        raise CalibrationError(f"images differ in size: {desc}; take all views in the camera mode you print with")
    if not sizes:
        raise CalibrationError("none of the images could be read")
    size = next(iter(sizes))
    for v, (_, img) in zip(views, images):
        if img is None:
            continue
        found = find_board(img, spec)
        if found is None:
            v.reason = "board not found (whole board in view, in focus, not glossy?)" if spec.kind == "checker" else "board not found"
        else:
            v.image_points, v.object_points = found
    good = [v for v in views if v.image_points is not None]
    if len(good) < min_views:
        missing = [v.name for v in views if v.reason]
        raise CalibrationError(f"the board was found in {len(good)} of {len(views)} images, {min_views} needed"
                               + (f" (not in: {', '.join(missing[:6])}{', ...' if len(missing) > 6 else ''})" if missing else "")
                               + ": take more views, the whole board in view")
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    result = _run_calibration(views, good, size, flags)
    # one round of outlier views: far above the median and above half a pixel
    errs = np.array([v.error_px for v in result.used])
    med = float(np.median(errs))
    bad = [v for v in result.used if v.error_px > max(3.0 * med, 0.5)]
    if bad and len(result.used) - len(bad) >= min_views:
        for v in bad:
            v.reason = f"dropped: error {v.error_px:.2f} px, {v.error_px / med:.1f}x the median (motion blur?)"
        dropped = [v.name for v in bad]
        result = _run_calibration(views, [v for v in result.used if not v.reason], size, flags)
        result.dropped = dropped
    _refuse_bad(result, max_rms, min_coverage, max_rel_std)
    return result


def _run_calibration(views, good, size, flags) -> IntrinsicsResult:
    obj = [v.object_points.astype(np.float32) for v in good]
    img = [v.image_points.astype(np.float32).reshape(-1, 1, 2) for v in good]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9)
    try:
        rms, K, dist, rvecs, tvecs, std_in, _, per_view = cv2.calibrateCameraExtended(
            obj, img, size, None, None, flags=flags, criteria=crit)
    except cv2.error as exc:
        raise CalibrationError(f"calibration failed in OpenCV ({exc.err}): the views are degenerate; vary the board's position and tilt") from None
    for v, r, t in zip(good, rvecs, tvecs):
        proj, _ = cv2.projectPoints(v.object_points, r, t, K, dist)
        v.error_px = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - v.image_points) ** 2, axis=1))))
        R, _ = cv2.Rodrigues(r)
        v.tilt_deg = float(math.degrees(math.acos(min(1.0, abs(R[2, 2])))))
        v.normal = R[:, 2] * (1 if R[2, 2] < 0 else -1)  # towards the camera, whichever way the corners were ordered
        v.reason = ""
    square = float(np.min(np.diff(np.unique(np.round(good[0].object_points[:, 0], 6))))) if good else 1.0
    return IntrinsicsResult(size, K, dist.ravel()[:5].copy(), float(rms), views, _coverage(good, size),
                            std_in.ravel()[:4].copy(), corner_noise_px=corner_noise_px(good, square, K, dist))


def corner_noise_px(views: Sequence[BoardView], square_mm: float, K: np.ndarray, dist: np.ndarray) -> float:
    """How precisely the corners themselves were located (2-D RMS px), barely relying on the model.

    The corners are undistorted with the fitted lens, then each 4x4 block of
    neighbouring corners is fitted by its own homography: a wrong or
    compromise camera errs smoothly over the image, so what the local fits
    leave is the corners' own noise.
    """
    ssr, dof = 0.0, 0
    for v in views:
        und = cv2.undistortPoints(v.image_points.reshape(-1, 1, 2), K, dist, None, K).reshape(-1, 2)
        idx = {tuple(k): n for n, k in enumerate(np.round(v.object_points[:, :2] / square_mm).astype(int))}
        keys = np.array(list(idx))
        for i0 in range(keys[:, 0].min(), keys[:, 0].max() - 2, 3):
            for j0 in range(keys[:, 1].min(), keys[:, 1].max() - 2, 3):
                block = [idx.get((i, j)) for i in range(i0, i0 + 4) for j in range(j0, j0 + 4)]
                if any(n is None for n in block):
                    continue
                src, dst = v.object_points[block, :2], und[block]
                H, _ = cv2.findHomography(src, dst, 0)
                if H is None:
                    continue
                r = cv2.perspectiveTransform(src.reshape(-1, 1, 2), H).reshape(-1, 2) - dst
                ssr += float(np.sum(r ** 2))
                dof += 2 * len(block) - 8
    return float(np.sqrt(2 * ssr / dof)) if dof else float("nan")


def _refuse_bad(res: IntrinsicsResult, max_rms: float, min_coverage: float, max_rel_std: float) -> None:
    if not math.isfinite(res.rms_px) or res.rms_px > max_rms:
        worst = sorted(res.used, key=lambda v: -v.error_px)[:3]
        raise CalibrationError(f"RMS reprojection error {res.rms_px:.2f} px is above the bound {max_rms} px "
                               f"(worst: {', '.join(f'{v.name} {v.error_px:.2f}' for v in worst)}): "
                               "retake blurred or moving views, check the board is flat")
    # one camera explains views taken with one camera down to the corners' own noise
    if math.isfinite(res.corner_noise_px) and res.rms_px > max(3 * res.corner_noise_px, 0.3):
        raise CalibrationError(f"the views are inconsistent: the best single camera leaves {res.rms_px:.2f} px RMS while the corners "
                               f"are located to {res.corner_noise_px:.2f} px: focus, zoom or resolution changed between views "
                               "(lock autofocus), or the board is not flat")
    if res.coverage < min_coverage:
        raise CalibrationError(f"the board corners cover {res.coverage:.0%} of the image, {min_coverage:.0%} needed: "
                               "add views with the board near the edges and corners of the image")
    # parallel boards (all square-on, or all at one angle) leave the focal length free, whatever
    # OpenCV's standard deviations say: the normals must spread both ways
    n = np.array([v.normal for v in res.used])
    d = n - n.mean(0)
    ev = np.sqrt(np.clip(np.linalg.eigvalsh(np.cov(d.T)), 0, None))[::-1]
    spread = np.degrees(np.arcsin(np.clip(ev[:2], 0, 1)))
    if spread[0] < 8.0 or spread[1] < 4.0:
        raise CalibrationError(f"the board faces the camera at nearly the same angle in every view (spread {spread[0]:.0f} / "
                               f"{spread[1]:.0f} deg): focal length poorly determined; tilt the board 20-40 degrees left, right, up and down")
    tilts = [v.tilt_deg for v in res.used]
    K, sd = res.camera_matrix, res.std_intrinsics
    w, h = res.image_size
    rel = max(sd[0] / K[0, 0], sd[1] / K[1, 1], sd[2] / w, sd[3] / h)
    if not np.all(np.isfinite(sd)) or rel > max_rel_std:
        hint = "tilt the board 20-40 degrees in several directions" if max(tilts) < 15 else "add views at other positions and tilts"
        raise CalibrationError(f"focal length / principal point poorly determined (1-sigma {rel:.1%} > {max_rel_std:.0%}): {hint}")
    if not (0 < K[0, 2] < w and 0 < K[1, 2] < h) or not 0.5 < K[0, 0] / K[1, 1] < 2.0:
        raise CalibrationError("implausible camera matrix (principal point outside the image or fx/fy far from 1): retake the views")


# ======================================================================
# The printed target for T_CN
# ======================================================================

@dataclass(frozen=True)
class TargetSpec:
    """A grid of `cols` x `rows` filled squares printed on the bed, one or two layers.

    Feature (i, j) sits at origin + (i*pitch, j*pitch), z = z_top; the square at
    grid index `marker` is `marker_scale` x larger, which (with the fact the
    camera sees the bed from above) makes the grid's orientation unambiguous.
    """

    cols: int = 5
    rows: int = 4
    pitch_mm: float = 6.0
    square_mm: float = 3.0
    origin: tuple[float, float] = (0.0, 0.0)   # bed XY of feature (0, 0)
    layers: int = 2
    layer_height: float = 0.2
    nozzle: float = 0.4
    marker: tuple[int, int] = (1, 0)
    marker_scale: float = 1.6

    def __post_init__(self):
        if self.cols < 3 or self.rows < 3:
            raise CalibrationError("the target needs at least 3x3 squares")
        if self.square_mm < 4 * self.nozzle:
            raise CalibrationError(f"squares of {self.square_mm} mm are too small for a {self.nozzle} mm nozzle (>= 4 line widths)")
        if self.pitch_mm - self.square_mm * (1 + self.marker_scale) / 2 < 2 * self.nozzle:
            raise CalibrationError("pitch too small: the marker square would touch its neighbours")
        mi, mj = self.marker
        if not (1 <= mi <= self.cols - 2 and mj in (0, self.rows - 1)):
            raise CalibrationError("the marker square must be on the first or last row, not in a corner")
        if not (1 <= self.layers <= 5 and 0.05 <= self.layer_height <= 0.8 * self.nozzle + 1e-9):
            raise CalibrationError("layers must be 1..5 and the layer height at most 0.8 x the nozzle")

    @classmethod
    def for_nozzle(cls, nozzle: float = 0.4, center: tuple[float, float] = (125.0, 105.0), **kw) -> "TargetSpec":
        """Squares of ~7.5 line widths (3 mm for a 0.4 mm nozzle), twice that apart."""
        square = round(max(3.0, 7.5 * nozzle), 2)
        pitch = round(2 * square, 2)
        cols, rows = kw.pop("cols", 5), kw.pop("rows", 4)
        origin = (center[0] - (cols - 1) * pitch / 2, center[1] - (rows - 1) * pitch / 2)
        kw.setdefault("layer_height", round(min(0.2, 0.6 * nozzle), 3))
        return cls(cols=cols, rows=rows, pitch_mm=pitch, square_mm=square, origin=origin, nozzle=nozzle, **kw)

    @property
    def z_top(self) -> float:
        return self.layers * self.layer_height

    @property
    def count(self) -> int:
        return self.cols * self.rows

    def grid(self) -> np.ndarray:
        """Grid indices (i, j) in feature order (row-major from (0, 0))."""
        return np.array([(i, j) for j in range(self.rows) for i in range(self.cols)], dtype=int)

    def features(self) -> np.ndarray:
        """Square centres (N, 3), bed frame, on the target's top surface."""
        g = self.grid().astype(float)
        xy = np.asarray(self.origin, float) + g * self.pitch_mm
        return np.column_stack([xy, np.full(len(xy), self.z_top)])

    def half_sizes(self) -> np.ndarray:
        hs = np.full(self.count, self.square_mm / 2)
        hs[self.index(*self.marker)] *= self.marker_scale
        return hs

    def index(self, i: int, j: int) -> int:
        return j * self.cols + i

    def outlines(self, per_edge: int = 8) -> list[np.ndarray]:
        """Each square's outline (per_edge*4, 3) in the bed frame (densely sampled: distortion bends edges)."""
        t = np.linspace(0, 1, per_edge, endpoint=False)
        unit = np.concatenate([np.column_stack([-1 + 2 * t, -np.ones_like(t)]), np.column_stack([np.ones_like(t), -1 + 2 * t]),
                               np.column_stack([1 - 2 * t, np.ones_like(t)]), np.column_stack([-np.ones_like(t), 1 - 2 * t])])
        out = []
        for c, hs in zip(self.features(), self.half_sizes()):
            xy = c[:2] + unit * hs
            out.append(np.column_stack([xy, np.full(len(xy), c[2])]))
        return out

    def bbox(self) -> tuple[float, float, float, float]:
        f, m = self.features(), float(self.half_sizes().max())
        return float(f[:, 0].min() - m), float(f[:, 1].min() - m), float(f[:, 0].max() + m), float(f[:, 1].max() + m)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["origin"], d["marker"] = list(self.origin), list(self.marker)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TargetSpec":
        try:
            kw = {k: d[k] for k in ("cols", "rows", "pitch_mm", "square_mm", "layers", "layer_height", "nozzle", "marker_scale")}
            kw["origin"] = tuple(float(v) for v in d["origin"])
            kw["marker"] = tuple(int(v) for v in d["marker"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"target description incomplete or malformed ({exc})") from None
        return cls(**kw)


# ---- target G-code ---------------------------------------------------

@dataclass
class PrintSettings:
    hotend: float = 210.0
    bed_temp: float = 60.0
    filament: float = 1.75
    speed: float = 20.0            # mm/s, printing
    travel: float = 120.0          # mm/s
    z_speed: float = 10.0          # mm/s
    retract: float = 0.8           # mm
    retract_speed: float = 35.0    # mm/s
    hop: float = 0.4               # mm, Z lift for travels
    flow: float = 1.0
    flavor: str = "marlin"         # "klipper" | "marlin": how a pause is written
    start_gcode: str | None = None
    end_gcode: str | None = None
    motors_on_min: float = 30.0    # idle timeout after the print (minutes): time to capture without re-homing


def _square_rings(cx: float, cy: float, half: float, w: float) -> list[np.ndarray]:
    """Concentric square paths from the outside in (the outer edge sits exactly at `half`)."""
    rings = []
    a = half - w / 2
    while a >= w / 2 - 1e-9:
        rings.append(np.array([[cx - a, cy - a], [cx + a, cy - a], [cx + a, cy + a], [cx - a, cy + a], [cx - a, cy - a]]))
        a -= w
    a_in = a + w - w / 2  # half-width of the hole left inside the last ring
    if a_in > 0.1 * w:
        r = max(a_in - w / 2, a_in / 2)   # a short line fills the hole the rings leave
        rings.append(np.array([[cx - r, cy], [cx + r, cy]]))
    return rings


def _fmt(v: float) -> str:
    s = f"{v:.3f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def check_target_on_bed(spec: TargetSpec, bed: tuple[float, float, float, float]) -> None:
    """The target inside the bed, clear of the prime line along the front edge."""
    xmin, ymin, xmax, ymax = bed
    bx = spec.bbox()
    if bx[0] < xmin + 2 or bx[1] < ymin + 10 or bx[2] > xmax - 2 or bx[3] > ymax - 2:
        raise CalibrationError(f"the target ({bx[0]:.1f},{bx[1]:.1f})-({bx[2]:.1f},{bx[3]:.1f}) does not fit on the bed "
                               f"{tuple(bed)}: move it with --center or give the right --bed")


def target_gcode(spec: TargetSpec, bed: tuple[float, float, float, float], settings: PrintSettings | None = None,
                 poses: Sequence[Pose] = (), visit: str = "none", dwell_s: float = 3.0) -> str:
    """G-code that prints the target (absolute XYZ, relative E, balanced retractions).

    With visit = "dwell" or "pause" the file then moves to every capture pose
    (heaters off first; Z first up, then XY, never down into the print) and
    waits there (G4) or pauses (Klipper PAUSE / Marlin M0) for the user to capture.
    """
    s = settings or PrintSettings()
    xmin, ymin, xmax, ymax = bed
    check_target_on_bed(spec, bed)
    prime_y = ymin + 5.0
    for i, p in enumerate(poses):
        if not (xmin <= p[0] <= xmax and ymin <= p[1] <= ymax) or p[2] < spec.z_top + 1.0:
            raise CalibrationError(f"capture pose {i + 1} {tuple(round(v, 2) for v in p)} is outside the bed or too low")
    w = 1.125 * spec.nozzle
    e_per_mm = w * spec.layer_height / (math.pi * (s.filament / 2) ** 2) * s.flow
    F, Ft, Fz, Fr = s.speed * 60, s.travel * 60, s.z_speed * 60, s.retract_speed * 60
    out: list[str] = [
        "; clp calibration target (clp calibrate extrinsics target)",
        f"; {spec.cols}x{spec.rows} squares of {_fmt(spec.square_mm)} mm, pitch {_fmt(spec.pitch_mm)} mm, feature (0,0) at "
        f"X{_fmt(spec.origin[0])} Y{_fmt(spec.origin[1])}, marker square at grid {spec.marker}",
        f"; {spec.layers} layer(s) of {_fmt(spec.layer_height)} mm, top at Z{_fmt(spec.z_top)}, nozzle {_fmt(spec.nozzle)} mm",
    ]
    if s.start_gcode is not None:
        out += ["; start G-code (user)", s.start_gcode.rstrip("\n")]
    else:
        out += [f"M140 S{_fmt(s.bed_temp)}", f"M104 S{_fmt(s.hotend)}", "G28", f"M190 S{_fmt(s.bed_temp)}", f"M109 S{_fmt(s.hotend)}"]
    out += ["G90", "M83", "G92 E0", f"G1 Z{_fmt(spec.z_top + 5)} F{_fmt(Fz)}"]
    # prime line along the front edge, clear of the target
    px0, px1 = xmin + 5.0, min(xmin + 65.0, xmax - 5.0)
    out += [f"G1 X{_fmt(px0)} Y{_fmt(prime_y)} F{_fmt(Ft)}", f"G1 Z{_fmt(spec.layer_height)} F{_fmt(Fz)}",
            f"G1 X{_fmt(px1)} E{_fmt((px1 - px0) * e_per_mm * 1.5)} F{_fmt(F)}",
            f"G1 E-{_fmt(s.retract)} F{_fmt(Fr)}", f"G1 Z{_fmt(spec.layer_height + s.hop)} F{_fmt(Fz)}"]
    half = spec.half_sizes()
    for layer in range(1, spec.layers + 1):
        z = layer * spec.layer_height
        out += [";LAYER_CHANGE", f";Z:{_fmt(z)}", f";HEIGHT:{_fmt(spec.layer_height)}"]
        for k, (c, hs) in enumerate(zip(spec.features(), half)):
            rings = _square_rings(c[0], c[1], hs, w)
            start = rings[0][0]
            out += [f"; square {k}", f"G1 Z{_fmt(z + s.hop)} F{_fmt(Fz)}", f"G1 X{_fmt(start[0])} Y{_fmt(start[1])} F{_fmt(Ft)}",
                    f"G1 Z{_fmt(z)} F{_fmt(Fz)}", f"G1 E{_fmt(s.retract)} F{_fmt(Fr)}", ";TYPE:External perimeter"]
            pos = start
            for n, ring in enumerate(rings):
                if n == 1:
                    out.append(";TYPE:Solid infill")
                for p in ring if n == 0 else np.vstack([ring[:1], ring]):
                    d = float(np.hypot(*(p - pos)))
                    if d > 1e-6:
                        out.append(f"G1 X{_fmt(p[0])} Y{_fmt(p[1])} E{d * e_per_mm:.5f} F{_fmt(F)}")
                    pos = p
            out += [f"G1 E-{_fmt(s.retract)} F{_fmt(Fr)}"]
        out += [f"G1 Z{_fmt(z + s.hop)} F{_fmt(Fz)}"]
    # the last retraction is balanced at the end (after heaters are off, over the prime line)
    safe_z = max([spec.z_top + 10.0] + [p[2] for p in poses])
    out += ["; target done", "M104 S0", "M140 S0", f"G1 Z{_fmt(safe_z)} F{_fmt(Fz)}"]
    if s.motors_on_min > 0:   # push the motors' idle timeout out: time to capture without homing again
        secs = int(round(s.motors_on_min * 60))
        out.append(f"SET_IDLE_TIMEOUT TIMEOUT={secs}" if s.flavor == "klipper" else f"M84 S{secs} ; stepper idle timeout only")
    if visit != "none" and poses:
        out.append("; capture poses (clp calibrate extrinsics solve takes the images in this order)")
        for i, p in enumerate(poses, 1):
            out += [f"; pose {i}", f"G1 Z{_fmt(safe_z)} F{_fmt(Fz)}", f"G1 X{_fmt(p[0])} Y{_fmt(p[1])} F{_fmt(Ft)}",
                    f"G1 Z{_fmt(p[2])} F{_fmt(Fz)}", "M400", f"M117 clp pose {i}/{len(poses)}"]
            if visit == "pause":
                out.append("PAUSE" if s.flavor == "klipper" else "M0 capture, then continue")
            else:
                out.append(f"G4 P{int(round(dwell_s * 1000))}")
        out.append(f"G1 Z{_fmt(safe_z)} F{_fmt(Fz)}")
    out += [f"G1 X{_fmt(px0)} Y{_fmt(prime_y)} F{_fmt(Ft)}", f"G1 E{_fmt(s.retract)} F{_fmt(Fr)}", "G92 E0"]
    if s.end_gcode is not None:
        out += ["; end G-code (user)", s.end_gcode.rstrip("\n")]
    out.append("; motors stay enabled so the capture poses keep their meaning")
    return "\n".join(out) + "\n"


# ---- capture poses ---------------------------------------------------

def capture_poses(spec: TargetSpec, guess: CameraModel, bed: tuple[float, float, float, float],
                  lifts: Sequence[float] = (3.0, 6.0, 9.0), spread: float = 0.6, margin: float = 0.08,
                  zmax: float = 200.0) -> list[Pose]:
    """Nozzle positions where the camera (per the rough `guess`) sees the whole target.

    At each lift (nozzle height above the target's top) the centre pose plus
    four diagonal ones, moved `spread` of the way to where the target would
    touch the image margin, so the views differ in position and scale.
    """
    centre = np.asarray(spec.features()[:, :2].mean(0))
    corners = np.array([[x, y, spec.z_top] for x, y in [(spec.bbox()[0], spec.bbox()[1]), (spec.bbox()[2], spec.bbox()[1]),
                                                       (spec.bbox()[2], spec.bbox()[3]), (spec.bbox()[0], spec.bbox()[3])]])
    m = margin * min(guess.image_size)
    poses: list[Pose] = []
    for lift in lifts:
        if lift < 1.0:
            raise CalibrationError(f"lift {lift} mm is too low over the target (>= 1 mm)")
        z = spec.z_top + lift
        if z > zmax:
            raise CalibrationError(f"lift {lift} mm exceeds the printer's Z limit {zmax}")
        hit = guess.pixel_to_bed(guess.camera_matrix[:2, 2][None, :], (0.0, 0.0, z), spec.z_top)[0]
        base = centre - hit
        if not np.all(np.isfinite(base)):
            raise CalibrationError("the camera guess does not look at the bed: give --camera-offset or a calibration with a rough T_camera_nozzle")
        if not guess.sees(corners, (base[0], base[1], z), m):
            raise CalibrationError(f"at lift {lift} mm the target does not fit in the camera's view (by the camera guess): "
                                   "use a larger lift or fewer squares (--grid)")
        poses.append((float(base[0]), float(base[1]), float(z)))
        for d in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
            lo, hi = 0.0, 60.0   # how far the head can move this way with the target still in view
            for _ in range(20):
                mid = (lo + hi) / 2
                p = base + np.array(d) * mid / math.sqrt(2)
                lo, hi = (mid, hi) if guess.sees(corners, (p[0], p[1], z), m) else (lo, mid)
            p = base + np.array(d) * spread * lo / math.sqrt(2)
            poses.append((float(p[0]), float(p[1]), float(z)))
    xmin, ymin, xmax, ymax = bed
    bad = [p for p in poses if not (xmin <= p[0] <= xmax and ymin <= p[1] <= ymax)]
    if bad:
        raise CalibrationError(f"{len(bad)} capture poses fall outside the bed (camera offset larger than the bed margin): "
                               "move the target with --center")
    return poses


def poses_document(spec: TargetSpec, poses: Sequence[Pose], guess: CameraModel | None = None) -> dict:
    doc = {"clp_calibration_target": 1, "target": spec.to_dict(),
           "features": [[round(float(v), 4) for v in f] for f in spec.features()],
           "poses": [{"i": i, "x": round(p[0], 3), "y": round(p[1], 3), "z": round(p[2], 3)} for i, p in enumerate(poses, 1)]}
    if guess is not None:
        doc["camera_guess_T_camera_nozzle"] = np.asarray(guess.T_camera_nozzle).round(4).tolist()
    return doc


def load_poses_document(text: str, source: str = "poses file") -> tuple[TargetSpec, list[Pose]]:
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"{source}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(d, dict) or d.get("clp_calibration_target") != 1 or "target" not in d:
        raise CalibrationError(f"{source}: not a poses file written by `clp calibrate extrinsics target`")
    spec = TargetSpec.from_dict(d["target"])
    try:
        poses = [(float(p["x"]), float(p["y"]), float(p["z"])) for p in d.get("poses", [])]
    except (KeyError, TypeError, ValueError):
        raise CalibrationError(f"{source}: malformed pose (each needs x, y, z)") from None
    return spec, poses


# ---- finding the target's squares -------------------------------------

@dataclass
class TargetDetection:
    pixels: np.ndarray | None        # (N, 2) square centroids in feature order, or None
    reason: str = ""
    polarity: str = ""               # "light" (squares brighter than the bed) or "dark"
    areas: np.ndarray | None = None  # px^2 per feature


def _blobs(gray: np.ndarray, light: bool, px_mm: float | None, spec: TargetSpec):
    g = gray.astype(np.float32)
    h, w = g.shape
    if px_mm:
        k = int(max(15, 2.5 * spec.pitch_mm * px_mm)) | 1
        close = int(max(1, round(0.6 * spec.nozzle * 1.5 * px_mm)))
    else:
        k, close = int(max(15, w // 8)) | 1, 1
    bg = cv2.blur(g, (k, k))
    diff = (g - bg) if light else (bg - g)
    diff = cv2.GaussianBlur(diff, (0, 0), max(0.8, min(2.0, close / 4)))  # noise only: the closing bridges the grooves
    d8 = cv2.normalize(np.clip(diff, 0, None), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    _, binary = cv2.threshold(d8, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    if close > 1:  # printed lines leave grooves: close them so a square is one blob
        binary = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_RECT, (close, close)))
    n, labels, stats, cents = cv2.connectedComponentsWithStats(binary, connectivity=8)
    keep = []
    amin = 30 if not px_mm else max(20.0, 0.15 * (spec.square_mm * px_mm) ** 2)
    amax = 0.05 * h * w if not px_mm else 6.0 * (spec.square_mm * spec.marker_scale * px_mm) ** 2
    for i in range(1, n):
        x, y, bw, bh, a = stats[i]
        if a < amin or a > amax or x <= 1 or y <= 1 or x + bw >= w - 1 or y + bh >= h - 1:
            continue
        if a / float(bw * bh) < 0.35 or max(bw, bh) > 3.5 * min(bw, bh):
            continue
        keep.append(i)
    if not keep:
        return np.zeros((0, 2)), np.zeros(0)
    # centroid weighted by coverage: (gray - local bed level) / (print level - bed level), one
    # level each per blob, so edge pixels count by how much of them the square covers and a
    # background that varies across the grid does not pull the centroid
    pts, areas = [], []
    sign = 1.0 if light else -1.0
    grow = cv2.getStructuringElement(cv2.MORPH_RECT, (5, 5))
    for i in keep:
        x, y, bw, bh, a = stats[i]
        pad = max(4, int(0.25 * max(bw, bh)))
        x0, y0, x1, y1 = max(0, x - pad), max(0, y - pad), min(w, x + bw + pad), min(h, y + bh + pad)
        own = (labels[y0:y1, x0:x1] == i).astype(np.uint8)
        near = cv2.dilate(own, grow)
        ring = (cv2.dilate(near, grow) > 0) & (near == 0) & (labels[y0:y1, x0:x1] == 0)
        patch = g[y0:y1, x0:x1] * sign
        if ring.sum() < 8:
            continue
        lo = float(np.median(patch[ring]))
        hi = float(np.percentile(patch[own > 0], 75))
        if hi - lo <= 1e-3:
            continue
        wgt = np.clip((patch - lo) / (hi - lo), 0, 1) * near
        mom = cv2.moments(wgt.astype(np.float32), binaryImage=False)
        if mom["m00"] <= 0:
            continue
        pts.append((x0 + mom["m10"] / mom["m00"], y0 + mom["m01"] / mom["m00"]))
        areas.append(float(a))
    return np.array(pts), np.array(areas)


def _predict(src: np.ndarray, dst: np.ndarray, at: tuple[int, int]) -> np.ndarray | None:
    """Image position of grid index `at` from nearby assigned ones: a homography when the
    points span two rows and two columns of at least two each (never three-collinear-only), else affine."""
    _, ci = np.unique(src[:, 0], return_counts=True)
    _, cj = np.unique(src[:, 1], return_counts=True)
    if (ci >= 2).sum() >= 2 and (cj >= 2).sum() >= 2:
        H, _ = cv2.findHomography(src, dst, 0)
        if H is not None and np.all(np.isfinite(H)):
            return cv2.perspectiveTransform(np.array([[at]], float), H)[0, 0]
    if len(src) < 3 or np.linalg.matrix_rank(src - src.mean(0)) < 2:
        return None
    A, *_ = np.linalg.lstsq(np.column_stack([src, np.ones(len(src))]), dst, rcond=None)
    return np.array([at[0], at[1], 1.0]) @ A


def _grow_grid(pts: np.ndarray, marker: int, spec: TargetSpec, mirrored: bool) -> np.ndarray | None:
    """Assign blobs to grid indices, starting at the marker and growing outwards."""
    mi, mj = spec.marker
    d = np.linalg.norm(pts - pts[marker], axis=1)
    d[marker] = np.inf
    near = np.argsort(d)[:3]
    if not np.all(np.isfinite(d[near])):
        return None
    # two of the three nearest sit on a line through the marker: the x neighbours
    best = None
    for a, b in ((0, 1), (0, 2), (1, 2)):
        u, v = pts[near[a]] - pts[marker], pts[near[b]] - pts[marker]
        cosang = float(np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v)))
        if best is None or cosang < best[0]:
            best = (cosang, a, b)
    if best[0] > -0.8:
        return None
    c = [x for x in range(3) if x not in best[1:]][0]
    pa, pb, pc = near[best[1]], near[best[2]], near[c]
    vy = pts[pc] - pts[marker]
    ua = pts[pa] - pts[marker]
    cross = ua[0] * vy[1] - ua[1] * vy[0]
    # seen from above, bed +x to +y turns clockwise in image coordinates (y down): cross < 0
    if (cross < 0) != (not mirrored):
        pa, pb = pb, pa
    # +y neighbour: grid (mi, mj+1) if the marker is on the bottom row, else it could be either side
    assign = {(mi, mj): marker, (mi + 1, mj): pa, (mi - 1, mj): pb}
    yj = mj + 1 if mj + 1 < spec.rows else mj - 1
    if yj != mj + 1:  # marker on the top row: the lone neighbour is -y, and the handedness flips
        assign = {(mi, mj): marker, (mi - 1, mj): pa, (mi + 1, mj): pb}
    assign[(mi, yj)] = pc
    for key in list(assign):
        if not (0 <= key[0] < spec.cols and 0 <= key[1] < spec.rows):
            return None
    used = set(assign.values())
    pitch_px = float(np.median([np.linalg.norm(pts[v] - pts[marker]) for k, v in assign.items() if k != (mi, mj)]))
    todo = True
    while todo:
        todo = False
        known = np.array(list(assign.keys()), float)
        kpts = np.array([pts[v] for v in assign.values()])
        for j in range(spec.rows):
            for i in range(spec.cols):
                if (i, j) in assign:
                    continue
                dist = np.abs(known - (i, j)).sum(1)
                if dist.min() > 1:
                    continue
                order = np.argsort(np.linalg.norm(known - (i, j), axis=1))[:9]
                q = _predict(known[order], kpts[order], (i, j))
                if q is None:
                    continue
                dd = np.linalg.norm(pts - q, axis=1)
                k = int(np.argmin(dd))
                if dd[k] < 0.3 * pitch_px and k not in used:
                    assign[(i, j)] = k
                    used.add(k)
                    todo = True
    if len(assign) != spec.count:
        return None
    return np.array([assign[(i, j)] for i, j in spec.grid()])


def find_target(image: np.ndarray, spec: TargetSpec, px_per_mm: float | None = None) -> TargetDetection:
    """The target's square centroids in one image, in feature order (or a reason why not).

    Squares may be lighter or darker than the bed (both are tried). The marker
    square is the one about marker_scale^2 larger than the median.
    """
    try:
        gray = _gray(image)
    except CalibrationError as exc:
        return TargetDetection(None, str(exc))
    if float(gray.std()) < 2.0:
        return TargetDetection(None, "blank image")
    reasons = []
    for light in (True, False):
        pts, areas = _blobs(gray, light, px_per_mm, spec)
        if len(pts) < spec.count:
            reasons.append(f"{len(pts)} {'light' if light else 'dark'} blobs")
            continue
        # the dots are the largest group of similar areas; the marker ~scale^2 times their area
        logs = np.log(areas)
        counts = [(np.abs(logs - la) < 0.35).sum() for la in logs]
        dot_area = float(np.median(areas[np.abs(logs - logs[int(np.argmax(counts))]) < 0.35]))
        ratio = areas / dot_area
        s2 = spec.marker_scale ** 2
        cands = [int(k) for k in np.argsort(-ratio) if s2 / 1.6 < ratio[k] < s2 * 1.6]
        if not cands:
            reasons.append(f"no marker square among {len(pts)} {'light' if light else 'dark'} blobs")
            continue
        sel = (ratio > 0.5) & (ratio < s2 * 1.6)
        idx = np.flatnonzero(sel)
        sub = pts[idx]
        for mirrored in (False, True):
            for cand in cands[:3]:
                if cand not in idx:
                    continue
                order = _grow_grid(sub, int(np.flatnonzero(idx == cand)[0]), spec, mirrored)
                if order is None:
                    continue
                if mirrored:
                    return TargetDetection(None, "the grid appears mirrored: turn off the camera's mirror/flip setting")
                return TargetDetection(sub[order], "", "light" if light else "dark", areas[idx][order])
        reasons.append(f"{'light' if light else 'dark'} blobs do not form the {spec.cols}x{spec.rows} grid")
    return TargetDetection(None, "target not found (" + "; ".join(reasons) + "): whole target in view, lit, in focus?")


# ---- solving T_CN ----------------------------------------------------

def _T_NB(n: Pose) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = -np.asarray(n, float)
    return T


def _rt_to_T(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, float).ravel()
    return T


def _rot_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return float(math.degrees(math.acos(max(-1.0, min(1.0, c)))))


def _mean_rotation(Rs: Sequence[np.ndarray]) -> np.ndarray:
    """Chordal L2 mean on SO(3): the rotation nearest the average matrix."""
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R


def centroid_bias(model: CameraModel, spec: TargetSpec, nozzle: Pose) -> np.ndarray:
    """Image centroid of each projected square minus the projection of its centre (px).

    Perspective and lens distortion move a blob's centroid off the projected
    centre by a fraction of a pixel; subtracting it removes that bias.
    """
    out = []
    for c, poly in zip(spec.features(), spec.outlines(per_edge=16)):
        p = model.project(poly, nozzle)
        x, y = p[:, 0], p[:, 1]
        xn, yn = np.roll(x, -1), np.roll(y, -1)
        cr = x * yn - xn * y
        a = cr.sum() / 2
        if abs(a) < 1e-9:
            out.append((0.0, 0.0))
            continue
        cen = np.array([((x + xn) * cr).sum(), ((y + yn) * cr).sum()]) / (6 * a)
        out.append(cen - model.project(c[None, :], nozzle)[0])
    return np.array(out)


@dataclass
class ExtrinsicsView:
    name: str
    pose: Pose
    pixels: np.ndarray | None = None
    reason: str = ""
    T_CN: np.ndarray | None = None           # this view's own estimate
    residual_mm_rms: float | None = None     # with the combined T_CN
    residual_mm_max: float | None = None
    reproj_px_rms: float | None = None
    inlier: bool = False


@dataclass
class ExtrinsicsResult:
    T_camera_nozzle: np.ndarray
    views: list[ExtrinsicsView]
    residual_mm_rms: float
    residual_mm_max: float
    reproj_px_rms: float
    spread_mm: float         # RMS distance of the per-view camera positions from the combined one
    spread_deg: float        # RMS angle of the per-view rotations from the combined one

    @property
    def inliers(self) -> list[ExtrinsicsView]:
        return [v for v in self.views if v.inlier]

    def summary(self) -> dict:
        T = self.T_camera_nozzle
        cam = -T[:3, :3].T @ T[:3, 3]
        return {
            "residual_mm_rms": round(self.residual_mm_rms, 4), "residual_mm_max": round(self.residual_mm_max, 4),
            "reproj_px_rms": round(self.reproj_px_rms, 3), "spread_mm": round(self.spread_mm, 4),
            "spread_deg": round(self.spread_deg, 4), "views_used": len(self.inliers), "views_total": len(self.views),
            "camera_in_nozzle_frame_mm": [round(float(v), 3) for v in cam],
            "T_camera_nozzle": T.round(6).tolist(),
            "per_view": [{"image": v.name, "pose": list(v.pose), "used": v.inlier, "reason": v.reason,
                          "residual_mm_rms": None if v.residual_mm_rms is None else round(v.residual_mm_rms, 4),
                          "residual_mm_max": None if v.residual_mm_max is None else round(v.residual_mm_max, 4)}
                         for v in self.views],
        }


def _view_pnp(model: CameraModel, spec: TargetSpec, view: ExtrinsicsView, pixels: np.ndarray) -> np.ndarray | None:
    f = spec.features()
    c0 = np.array([f[:, 0].mean(), f[:, 1].mean(), spec.z_top])
    local = f - c0  # z = 0: IPPE wants the plane as given
    ok, rvecs, tvecs, errs = cv2.solvePnPGeneric(local, pixels.reshape(-1, 1, 2), model.camera_matrix, model.dist_coeffs,
                                                 flags=cv2.SOLVEPNP_IPPE)
    if not ok or not len(rvecs):
        return None
    r, t = cv2.solvePnPRefineLM(local, pixels.reshape(-1, 1, 2), model.camera_matrix, model.dist_coeffs,
                                rvecs[0].copy(), tvecs[0].copy())
    T_CL = _rt_to_T(r, t)
    T_LB = np.eye(4)
    T_LB[:3, 3] = -c0
    T_CB = T_CL @ T_LB
    return T_CB @ np.linalg.inv(_T_NB(view.pose))


def _joint(model: CameraModel, spec: TargetSpec, views: Sequence[ExtrinsicsView], T0: np.ndarray,
           bias: bool) -> np.ndarray:
    """One PnP over all views: target points in the nozzle frame (p - n) against their pixels."""
    obj, img = [], []
    m = CameraModel(model.image_size, model.camera_matrix, model.dist_coeffs, T0)
    for v in views:
        px = v.pixels - (centroid_bias(m, spec, v.pose) if bias else 0.0)
        obj.append(spec.features() - np.asarray(v.pose))
        img.append(px)
    obj, img = np.vstack(obj), np.vstack(img).reshape(-1, 1, 2)
    r0, _ = cv2.Rodrigues(T0[:3, :3])
    r, t = cv2.solvePnPRefineLM(obj, img, model.camera_matrix, model.dist_coeffs, r0.copy(), T0[:3, 3].reshape(3, 1).copy(),
                                (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    return _rt_to_T(r, t)


def _scale_hint(model: CameraModel, pose: Pose, z: float) -> float | None:
    """px/mm on the target by the model, or None when a rough T_CN does not even see the bed."""
    try:
        with np.errstate(all="ignore"):
            v = model.px_per_mm(pose, z)
    except (cv2.error, ValueError, ZeroDivisionError):
        return None
    return v if math.isfinite(v) and 0.5 < v < 500 else None


def solve_extrinsics(model: CameraModel, spec: TargetSpec, poses: Sequence[Pose],
                     images: Sequence[tuple[str, np.ndarray | None]], *, min_views: int = 3,
                     max_residual_mm: float = 0.5) -> ExtrinsicsResult:
    """T_CN from images of the printed target taken at the known nozzle poses (in order).

    Per view: find the squares, solvePnP (IPPE + LM) gives T_CB, and with the
    known T_NB, T_CN = T_CB . T_NB^-1. Views whose estimate is far from the
    median (position and rotation) are dropped; the rest are refined jointly
    (one PnP over every view's points in the nozzle frame), once more after
    removing the perspective/distortion bias of blob centroids. The residual is
    the distance on the target's plane between each square's known bed XY and
    where its detected centroid maps back through the solved model.
    """
    if len(images) != len(poses):
        raise CalibrationError(f"{len(images)} images for {len(poses)} poses: give one image per pose, in pose order")
    views = [ExtrinsicsView(name, tuple(float(v) for v in p)) for (name, _), p in zip(images, poses)]
    for v, (_, img) in zip(views, images):
        if img is None:
            v.reason = "unreadable image"
            continue
        if (img.shape[1], img.shape[0]) != tuple(model.image_size):
            v.reason = f"image is {img.shape[1]}x{img.shape[0]}, the calibration is {model.image_size[0]}x{model.image_size[1]}"
            continue
        hint = _scale_hint(model, v.pose, spec.z_top)
        det = find_target(img, spec, hint)
        if det.pixels is None and hint is not None:
            det = find_target(img, spec, None)
        if det.pixels is None:
            v.reason = det.reason
            continue
        v.pixels = det.pixels
        v.T_CN = _view_pnp(model, spec, v, det.pixels)
        if v.T_CN is None:
            v.reason = "solvePnP failed"
    found = [v for v in views if v.T_CN is not None]
    if len(found) < min_views:
        why = "; ".join(f"{v.name}: {v.reason}" for v in views if v.reason)[:400]
        raise CalibrationError(f"the target was found in {len(found)} of {len(views)} images, {min_views} needed ({why})")
    # robust combination: median position / mean rotation, drop views far from them
    cams = np.array([-v.T_CN[:3, :3].T @ v.T_CN[:3, 3] for v in found])
    Rs = [v.T_CN[:3, :3] for v in found]
    c_med = np.median(cams, axis=0)
    R_med = _mean_rotation(Rs)
    for _ in range(3):
        dpos = np.linalg.norm(cams - c_med, axis=1)
        drot = np.array([_rot_angle_deg(R_med, R) for R in Rs])
        # robust spread, floored (perfect images agree too well) and capped (real views agree to
        # a fraction of a mm: a view farther off is wrong, however many are)
        tol_p = min(max(4.0 * 1.4826 * float(np.median(np.abs(dpos - np.median(dpos)))) + float(np.median(dpos)), 0.3), 1.5)
        tol_r = min(max(4.0 * 1.4826 * float(np.median(np.abs(drot - np.median(drot)))) + float(np.median(drot)), 0.3), 1.5)
        keep = (dpos <= tol_p) & (drot <= tol_r)
        if keep.sum() == 0:
            break
        c_med = np.median(cams[keep], axis=0)
        R_med = _mean_rotation([R for R, k in zip(Rs, keep) if k])
    for v, k, dp, dr in zip(found, keep, dpos, drot):
        v.inlier = bool(k)
        if not k:
            v.reason = f"disagrees with the other views by {dp:.2f} mm / {dr:.2f} deg (wrong pose order, or the head moved?)"
    inl = [v for v in found if v.inlier]
    if len(inl) < max(min_views, (len(found) + 1) // 2):   # a majority must agree, or which ones are right is a guess
        raise CalibrationError(f"only {len(inl)} of {len(found)} views agree on T_camera_nozzle: check the images are in pose order "
                               "and the camera is rigidly mounted")
    T0 = np.eye(4)
    T0[:3, :3] = R_med
    T0[:3, 3] = -R_med @ c_med
    T = _joint(model, spec, inl, T0, bias=False)
    T = _joint(model, spec, inl, T, bias=True)
    T = _joint(model, spec, inl, T, bias=True)
    res = _residuals(CameraModel(model.image_size, model.camera_matrix, model.dist_coeffs, T), spec, views)
    Rs_in = [v.T_CN[:3, :3] for v in inl]
    cam = -T[:3, :3].T @ T[:3, 3]
    spread_mm = float(np.sqrt(np.mean([np.sum((-v.T_CN[:3, :3].T @ v.T_CN[:3, 3] - cam) ** 2) for v in inl])))
    spread_deg = float(np.sqrt(np.mean([_rot_angle_deg(T[:3, :3], R) ** 2 for R in Rs_in])))
    result = ExtrinsicsResult(T, views, *res, spread_mm, spread_deg)
    if result.residual_mm_rms > max_residual_mm:
        raise CalibrationError(f"residual {result.residual_mm_rms:.3f} mm RMS at the bed is above the bound {max_residual_mm} mm: "
                               "check the intrinsics, that the target printed flat and the images match the poses")
    return result


def _residuals(model: CameraModel, spec: TargetSpec, views: Sequence[ExtrinsicsView]) -> tuple[float, float, float]:
    all_mm, all_px = [], []
    truth = spec.features()
    for v in views:
        if v.pixels is None:
            continue
        px = v.pixels - centroid_bias(model, spec, v.pose)
        xy = model.pixel_to_bed(px, v.pose, spec.z_top)
        e = np.linalg.norm(xy - truth[:, :2], axis=1)
        v.residual_mm_rms = float(np.sqrt(np.mean(e ** 2)))
        v.residual_mm_max = float(e.max())
        ep = np.linalg.norm(model.project(truth, v.pose) - px, axis=1)
        v.reproj_px_rms = float(np.sqrt(np.mean(ep ** 2)))
        if v.inlier:
            all_mm.append(e)
            all_px.append(ep)
    e, ep = np.concatenate(all_mm), np.concatenate(all_px)
    return float(np.sqrt(np.mean(e ** 2))), float(e.max()), float(np.sqrt(np.mean(ep ** 2)))


# ======================================================================
# The check overlay
# ======================================================================

def overlay(image: np.ndarray, model: CameraModel, nozzle: Pose, outlines: Iterable[np.ndarray],
            points: np.ndarray | None = None, lines: Sequence[str] = (), color=(0, 255, 0)) -> np.ndarray:
    """The image with the projected outlines (bed-frame polylines, closed) and crosses at `points`."""
    out = image.copy() if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    thick = max(1, int(round(min(model.image_size) / 500)))
    for poly in outlines:
        p = model.project(np.asarray(poly, float), nozzle)
        if len(p) and np.all(np.isfinite(p)):
            cv2.polylines(out, [np.round(p * 16).astype(np.int32)], True, color, thick, cv2.LINE_AA, shift=4)
    if points is not None and len(points):
        s = 4 * thick
        for x, y in np.asarray(points, float):
            if np.isfinite(x) and np.isfinite(y):
                c = (int(round(x)), int(round(y)))
                cv2.line(out, (c[0] - s, c[1]), (c[0] + s, c[1]), (0, 0, 255), thick, cv2.LINE_AA)
                cv2.line(out, (c[0], c[1] - s), (c[0], c[1] + s), (0, 0, 255), thick, cv2.LINE_AA)
    scale = max(0.5, min(model.image_size) / 900)
    for k, text in enumerate(lines):
        org = (int(10 * scale), int((30 + 32 * k) * scale))
        cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.8 * scale, (0, 0, 0), int(4 * scale), cv2.LINE_AA)
        cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.8 * scale, (255, 255, 255), max(1, int(1.5 * scale)), cv2.LINE_AA)
    return out


def check_target(image: np.ndarray, model: CameraModel, spec: TargetSpec, nozzle: Pose) -> dict:
    """How far the target's detected squares sit from where the calibration puts them (mm at the bed)."""
    hint = _scale_hint(model, nozzle, spec.z_top)
    det = find_target(image, spec, hint)
    if det.pixels is None and hint is not None:
        det = find_target(image, spec, None)
    if det.pixels is None:
        return {"found": False, "reason": det.reason}
    px = det.pixels - centroid_bias(model, spec, nozzle)
    xy = model.pixel_to_bed(px, nozzle, spec.z_top)
    d = xy - spec.features()[:, :2]
    e = np.linalg.norm(d, axis=1)
    return {"found": True, "offset_mm_mean": [round(float(v), 4) for v in d.mean(0)], "error_mm_rms": round(float(np.sqrt(np.mean(e ** 2))), 4),
            "error_mm_max": round(float(e.max()), 4), "detected_px": det.pixels}


# ======================================================================
# Synthetic views (tests, benchmarks, demos): a known camera looking at a known plane
# ======================================================================

_MAPS: dict = {}


def _distort_maps(model: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel of the real (distorted) image, where it lies in the ideal pinhole image."""
    key = (tuple(model.image_size), model.camera_matrix.tobytes(), np.asarray(model.dist_coeffs, float).tobytes())
    if key not in _MAPS:
        w, h = model.image_size
        xx, yy = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pts = np.stack([xx.ravel(), yy.ravel()], axis=1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-9)
        und = cv2.undistortPointsIter(pts, model.camera_matrix, model.dist_coeffs, None, model.camera_matrix, crit) \
            if hasattr(cv2, "undistortPointsIter") else \
            cv2.undistortPoints(pts, model.camera_matrix, model.dist_coeffs, None, model.camera_matrix, criteria=crit)
        und = und.reshape(h, w, 2).astype(np.float32)
        if len(_MAPS) > 4:
            _MAPS.clear()
        _MAPS[key] = (und[..., 0].copy(), und[..., 1].copy())
    return _MAPS[key]


def render_plane(model: CameraModel, T_CP: np.ndarray, texture: np.ndarray, mm_per_texel: float,
                 origin_mm: tuple[float, float], background: float = 90.0, blur_px: float = 0.7,
                 noise: float = 2.0, seed: int = 0, vignette: float = 0.15) -> np.ndarray:
    """Grayscale view of a textured plane: texel (u, v) is at plane point origin + (u, v)*mm_per_texel, z = 0.

    T_CP maps plane points into the camera. The ideal pinhole image is drawn by
    a homography, then bent by the lens distortion with a remap; blur, a light
    fall-off towards the corners and Gaussian noise follow.
    """
    w, h = model.image_size
    K = model.camera_matrix
    A = np.array([[mm_per_texel, 0, origin_mm[0]], [0, mm_per_texel, origin_mm[1]], [0, 0, 1.0]])
    H = K @ np.column_stack([T_CP[:3, 0], T_CP[:3, 1], T_CP[:3, 3]]) @ A
    # render the ideal image with a margin: distortion pulls in pixels from outside the frame
    pad = int(0.25 * max(w, h))
    Tpad = np.array([[1, 0, pad], [0, 1, pad], [0, 0, 1.0]])
    # pre-blur the texture to about one output pixel so the homography does not alias
    th, tw = texture.shape[:2]
    q = cv2.perspectiveTransform(np.array([[[tw / 2, th / 2], [tw / 2 + 1, th / 2], [tw / 2, th / 2 + 1]]], float), H)[0]
    a, b = q[1] - q[0], q[2] - q[0]
    scale = float(np.sqrt(abs(a[0] * b[1] - a[1] * b[0])))  # output px per texel near the middle
    tex = texture.astype(np.float32)
    if scale < 0.8:
        tex = cv2.GaussianBlur(tex, (0, 0), 0.5 / max(scale, 1e-3))
    ideal = cv2.warpPerspective(tex, Tpad @ H, (w + 2 * pad, h + 2 * pad), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=float(background))
    mx, my = _distort_maps(model)
    img = cv2.remap(ideal, mx + pad, my + pad, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float(background))
    if vignette:
        yy, xx = np.mgrid[0:h, 0:w]
        r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        img = img * (1 - vignette * r2).astype(np.float32)
    if blur_px:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    if noise:
        img = img + np.random.default_rng(seed).normal(0, noise, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def render_board_view(model: CameraModel, spec: BoardSpec, T_CP: np.ndarray, px_per_square: int = 40, **kw) -> np.ndarray:
    """The board (its quiet zone included) seen by `model`; T_CP maps board mm (corner (0,0) of the squares) into the camera."""
    tex = board_image(spec, px_per_square).astype(np.float32) * (200 / 255) + 25  # paper is not pure white, ink not pure black
    mm = spec.square_mm / px_per_square
    return render_plane(model, T_CP, tex, mm, (-spec.square_mm, -spec.square_mm), **kw)


def target_texture(spec: TargetSpec, px_per_mm: float = 20.0, margin_mm: float = 60.0, bed_level: float = 70.0,
                   print_level: float = 190.0, seed: int = 0) -> tuple[np.ndarray, tuple[float, float], float]:
    """A bed region with the printed target on it: (texture, origin_mm, mm_per_texel).

    The squares carry the grooves between printed lines (a little darker) so a
    finder that splits them into stripes fails here as it would on a real print.
    """
    x0, y0, x1, y1 = spec.bbox()
    ox, oy = x0 - margin_mm, y0 - margin_mm
    W, H = int((x1 - x0 + 2 * margin_mm) * px_per_mm), int((y1 - y0 + 2 * margin_mm) * px_per_mm)
    rng = np.random.default_rng(seed)
    bed = np.full((H, W), bed_level, np.float32) + cv2.GaussianBlur(rng.normal(0, 6, (H, W)).astype(np.float32), (0, 0), 3)
    w, groove = 1.125 * spec.nozzle, 0.08

    def square(cx, cy, half, level):
        # exact area coverage of each texel (squares are axis-aligned on the bed): separable
        u0, u1 = (cx - half - ox) * px_per_mm, (cx + half - ox) * px_per_mm
        v0, v1 = (cy - half - oy) * px_per_mm, (cy + half - oy) * px_per_mm
        i0, i1, j0, j1 = int(u0) - 1, int(u1) + 2, int(v0) - 1, int(v1) + 2
        u, v = np.arange(i0, i1, dtype=np.float32), np.arange(j0, j1, dtype=np.float32)
        cu = np.clip(np.minimum(u1, u + 0.5) - np.maximum(u0, u - 0.5), 0, 1)
        cv_ = np.clip(np.minimum(v1, v + 0.5) - np.maximum(v0, v - 0.5), 0, 1)
        cov = np.outer(cv_, cu)
        patch = bed[j0:j1, i0:i1]
        patch[...] = patch * (1 - cov) + level * cov

    for c, hs in zip(spec.features(), spec.half_sizes()):
        square(c[0], c[1], hs, print_level)
        b = hs - w
        while b > w / 2:   # the grooves between concentric printed lines
            square(c[0], c[1], b + groove / 2, print_level - 25)
            square(c[0], c[1], b - groove / 2, print_level)
            b -= w
    return bed, (ox, oy), 1.0 / px_per_mm


def render_target_view(model: CameraModel, spec: TargetSpec, nozzle: Pose, texture=None, **kw) -> np.ndarray:
    """The printed target seen by `model` with the nozzle at `nozzle`."""
    tex, origin, mm = texture if texture is not None else target_texture(spec)
    T_CB = model.T_camera_bed(nozzle)
    T_BP = np.eye(4)
    T_BP[2, 3] = spec.z_top
    kw.setdefault("background", 70.0)
    return render_plane(model, T_CB @ T_BP, tex, mm, origin, **kw)
