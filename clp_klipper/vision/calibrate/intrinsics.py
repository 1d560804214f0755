"""Intrinsics from photos of the board: corners, coverage, OpenCV's calibration, and the refusals."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from ...errors import CalibrationError
from .board import BoardSpec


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


def to_gray(image: np.ndarray) -> np.ndarray:
    if image is None or not hasattr(image, "ndim") or image.size == 0:
        raise CalibrationError("empty image")
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    return image if image.dtype == np.uint8 else cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def find_board(image: np.ndarray, spec: BoardSpec) -> tuple[np.ndarray, np.ndarray] | None:
    """Corners of the board in one image: (image_points (N,2), object_points (N,3)), or None."""
    gray = to_gray(image)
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
