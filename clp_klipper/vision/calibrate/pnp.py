"""Solving T_CN: every view adds known points of the nozzle frame, all views one PnP problem."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from ...errors import CalibrationError
from ..camera import CameraModel, Pose
from .blobs import find_target
from .target import TargetSpec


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


def scale_hint(model: CameraModel, pose: Pose, z: float) -> float | None:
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
        hint = scale_hint(model, v.pose, spec.z_top)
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
