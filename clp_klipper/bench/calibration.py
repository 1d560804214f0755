"""Calibration figures on rendered views of a known camera (no camera or printer here).

* intrinsics: time and worst relative error of fx, fy, cx, cy from 12 checkerboard views (1280x720);
* the target finder on 4K views of the paper-like head camera (35.8 px/mm), against OpenCV's
  SimpleBlobDetector on the same images (the named peer: the blob finder behind
  cv2.findCirclesGrid): time per image and centre error against the truth;
* T_camera_nozzle: time of the solve and its error in mm and degrees.
"""
from __future__ import annotations

import math
import time

import cv2
import numpy as np

from ..vision import calibrate as cal
from ..vision.camera import CameraModel, look_down_T_CN

NAME = "calibration"


def _pose_err(T, T0) -> tuple[float, float]:
    c, c0 = -T[:3, :3].T @ T[:3, 3], -T0[:3, :3].T @ T0[:3, 3]
    ang = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(T[:3, :3].T @ T0[:3, :3]) - 1) / 2))))
    return float(np.linalg.norm(c - c0)), ang


def _board_views(model: CameraModel, spec: cal.BoardSpec, n: int, seed: int = 3):
    rng = np.random.default_rng(seed)
    bw, bh = spec.size_mm
    out = []
    while len(out) < n:
        R = cv2.Rodrigues(np.radians([rng.uniform(-38, 38), rng.uniform(-38, 38), rng.uniform(-25, 25)]))[0]
        k = len(out) % 12
        u = (0.2 + 0.6 * (k % 4) / 3) * model.width
        v = (0.22 + 0.56 * (k // 4) / 2) * model.height
        c = np.linalg.solve(model.camera_matrix, [u, v, 1.0]) * 75 * rng.uniform(0.9, 1.25)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, c - R @ np.array([bw / 2, bh / 2, 0])
        corners = np.array([[-6, -6, 0], [bw + 6, -6, 0], [bw + 6, bh + 6, 0], [-6, bh + 6, 0]], float)
        px, _ = cv2.projectPoints(corners, cv2.Rodrigues(R)[0], T[:3, 3], model.camera_matrix, model.dist_coeffs)
        if np.all((px.reshape(-1, 2) > 5) & (px.reshape(-1, 2) < np.array(model.image_size) - 5)):
            out.append((f"b{len(out)}", cal.render_board_view(model, spec, T, seed=len(out))))
    return out


def _peer_blobs(img: np.ndarray, spec: cal.TargetSpec, px_mm: float) -> np.ndarray:
    """Square centres by cv2.SimpleBlobDetector, tuned to the expected size (which it needs)."""
    p = cv2.SimpleBlobDetector_Params()
    p.filterByColor, p.blobColor = True, 255
    p.filterByArea = True
    a = (spec.square_mm * px_mm) ** 2
    p.minArea, p.maxArea = 0.3 * a, 4.0 * a * spec.marker_scale ** 2
    p.filterByCircularity = p.filterByInertia = p.filterByConvexity = False
    det = cv2.SimpleBlobDetector_create(p)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
    return np.array([k.pt for k in det.detect(gray)]).reshape(-1, 2)


def _nearest_err(found: np.ndarray, truth: np.ndarray) -> float:
    if len(found) == 0:
        return float("nan")
    d = np.linalg.norm(found[None, :, :] - truth[:, None, :], axis=2).min(axis=1)
    return float(np.sqrt(np.mean(d ** 2)))


def run(quick: bool = False) -> dict:
    out: dict = {}
    # ---- intrinsics at 1280x720
    K = np.array([[660.0, 0, 646.5], [0, 663.0, 357.0], [0, 0, 1]])
    cam = CameraModel((1280, 720), K, np.array([-0.11, 0.06, 0.0007, -0.0005, 0.0]), np.eye(4))
    board = cal.BoardSpec("checker", 10, 7, 6.0)
    views = _board_views(cam, board, 12)
    t0 = time.perf_counter()
    res = cal.calibrate_intrinsics(views, board)
    out["intrinsics_12_views_s"] = round(time.perf_counter() - t0, 3)
    Kr = res.camera_matrix
    out["intrinsics_max_rel_err_pct"] = round(100 * float(np.max(np.abs(
        [Kr[0, 0] / K[0, 0] - 1, Kr[1, 1] / K[1, 1] - 1, Kr[0, 2] / K[0, 2] - 1, Kr[1, 2] / K[1, 2] - 1]))), 4)
    out["intrinsics_rms_px"] = round(res.rms_px, 4)

    # ---- the target at 4K, the paper-like camera tilted 10 deg and a little askew
    true = CameraModel.example(tilt_deg=10.0)
    true.dist_coeffs = np.array([-0.05, 0.02, 0.0, 0.0, 0.0])
    Q = cv2.Rodrigues(np.radians([0.8, -1.2, 2.0]))[0]
    true.T_camera_nozzle[:3, :3] = Q @ true.T_camera_nozzle[:3, :3]
    true.T_camera_nozzle[:3, 3] = Q @ true.T_camera_nozzle[:3, 3]
    guess = CameraModel(true.image_size, true.camera_matrix, true.dist_coeffs, look_down_T_CN((1.5, -42.0, 57.0), 7.0))
    spec = cal.TargetSpec.for_nozzle(0.4, center=(120.0, 100.0))
    poses = cal.capture_poses(spec, guess, (0.0, 0.0, 250.0, 210.0), lifts=(3.0, 6.0) if quick else (3.0, 6.0, 9.0))
    tex = cal.target_texture(spec, px_per_mm=40.0, margin_mm=25.0)
    imgs = [(f"p{k}", cal.render_target_view(true, spec, p, texture=tex, seed=k, noise=3.0, blur_px=1.5))
            for k, p in enumerate(poses)]
    ours_t, peer_t, ours_e, peer_e = [], [], [], []
    for (_, img), p in zip(imgs, poses):
        truth = true.project(spec.features(), p) + cal.centroid_bias(true, spec, p)
        ppm = true.px_per_mm(p, spec.z_top)
        t0 = time.perf_counter()
        det = cal.find_target(img, spec, ppm)
        ours_t.append(time.perf_counter() - t0)
        ours_e.append(_nearest_err(det.pixels if det.pixels is not None else np.zeros((0, 2)), truth))
        t0 = time.perf_counter()
        blobs = _peer_blobs(img, spec, ppm)
        peer_t.append(time.perf_counter() - t0)
        peer_e.append(_nearest_err(blobs, truth))
    out["finder_4k_ms"] = round(1000 * float(np.median(ours_t)), 1)
    out["peer_blobdetector_4k_ms"] = round(1000 * float(np.median(peer_t)), 1)
    out["finder_time_ratio_vs_peer"] = round(float(np.median(ours_t) / np.median(peer_t)), 2)
    out["finder_centre_err_px"] = round(float(np.nanmean(ours_e)), 4)
    out["peer_centre_err_px"] = round(float(np.nanmean(peer_e)), 4)
    out["finder_found"] = f"{sum(np.isfinite(ours_e))}/{len(imgs)}"
    t0 = time.perf_counter()
    ext = cal.solve_extrinsics(guess, spec, poses, imgs)
    out["extrinsics_solve_s"] = round(time.perf_counter() - t0, 3)
    out["extrinsics_views"] = len(imgs)
    dmm, ddeg = _pose_err(ext.T_camera_nozzle, true.T_camera_nozzle)
    out["T_CN_err_mm"] = round(dmm, 4)
    out["T_CN_err_deg"] = round(ddeg, 4)
    out["residual_mm_rms"] = round(ext.residual_mm_rms, 4)
    out["target_px_per_mm"] = round(true.px_per_mm(poses[0], spec.z_top), 2)
    return out
