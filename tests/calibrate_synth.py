"""A known synthetic head camera and its views of the board and of the printed target.

The physical camera and printer cannot run here, so the images are rendered
(real OpenCV projection with the true lens distortion, area-exact
anti-aliasing, blur, noise, vignetting); the code under test never sees the
true camera, only the images and the nozzle poses.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from clp_klipper.vision import calibrate as cal
from clp_klipper.vision.camera import CameraModel, look_down_T_CN

SIZE = (1280, 720)
K_TRUE = np.array([[660.0, 0, 646.5], [0, 663.0, 357.0], [0, 0, 1]])
DIST_TRUE = np.array([-0.11, 0.06, 0.0007, -0.0005, 0.0])
BOARD = cal.BoardSpec("checker", 10, 7, 6.0)


def true_T_CN() -> np.ndarray:
    """Camera 38 mm in front of and 52 mm above the tip, tilted 12 deg, a little askew."""
    T = look_down_T_CN((2.0, -38.0, 52.0), tilt_deg=12.0)
    T[:3, :3] = cv2.Rodrigues(np.radians([1.5, -2.0, 3.0]))[0] @ T[:3, :3]
    T[:3, 3] = cv2.Rodrigues(np.radians([1.5, -2.0, 3.0]))[0] @ T[:3, 3]
    return T


def true_camera() -> CameraModel:
    return CameraModel(SIZE, K_TRUE.copy(), DIST_TRUE.copy(), true_T_CN())


def rough_guess(model: CameraModel) -> CameraModel:
    """What a user starts from: the intrinsics, the camera offset measured with a ruler (mm off), no tilt known."""
    return CameraModel(model.image_size, model.camera_matrix, model.dist_coeffs, look_down_T_CN((0.0, -40.0, 55.0), 8.0))


def board_poses(n: int, seed: int = 0, spec: cal.BoardSpec = BOARD, model: CameraModel | None = None,
                distance: float = 75.0) -> list[np.ndarray]:
    """n board poses (T_camera_board) spread over the image, tilted up to ~40 deg, whole board in view."""
    model = model or true_camera()
    rng = np.random.default_rng(seed)
    bw, bh = spec.size_mm
    corners = np.array([[-spec.square_mm, -spec.square_mm, 0], [bw + spec.square_mm, -spec.square_mm, 0],
                        [bw + spec.square_mm, bh + spec.square_mm, 0], [-spec.square_mm, bh + spec.square_mm, 0]])
    out = []
    for _ in range(200 * n):
        if len(out) == n:
            break
        rv = np.radians([rng.uniform(-38, 38), rng.uniform(-38, 38), rng.uniform(-25, 25)])
        R = cv2.Rodrigues(rv)[0]
        # board centres stratified over the image (a user moves the board into every region)
        k = len(out) % 12
        u = (0.2 + 0.6 * (k % 4) / 3 + rng.uniform(-0.05, 0.05)) * model.image_size[0]
        v = (0.22 + 0.56 * (k // 4) / 2 + rng.uniform(-0.05, 0.05)) * model.image_size[1]
        z = distance * rng.uniform(0.9, 1.25)
        ray = np.linalg.solve(model.camera_matrix, [u, v, 1.0])
        c = ray * z
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = c - R @ np.array([bw / 2, bh / 2, 0])
        px, _ = cv2.projectPoints(corners, cv2.Rodrigues(R)[0], T[:3, 3], model.camera_matrix, model.dist_coeffs)
        px = px.reshape(-1, 2)
        if np.all((px > 5) & (px < np.array(model.image_size) - 5)):
            out.append(T)
    assert len(out) == n, "board poses: the board does not fit the view at this distance"
    return out


def board_views(n: int, seed: int = 0, spec: cal.BoardSpec = BOARD, model: CameraModel | None = None, distance: float = 75.0):
    model = model or true_camera()
    return [(f"board{k:02d}.png", cal.render_board_view(model, spec, T, seed=seed * 100 + k, noise=2.0, blur_px=0.8))
            for k, T in enumerate(board_poses(n, seed, spec, model, distance))]


def target_views(spec: cal.TargetSpec, poses, model: CameraModel | None = None, seed: int = 0):
    model = model or true_camera()
    tex = cal.target_texture(spec, seed=seed)
    return [(f"pose{k:02d}.png", cal.render_target_view(model, spec, p, texture=tex, seed=seed * 100 + k, noise=3.0, blur_px=1.0))
            for k, p in enumerate(poses, 1)]


def pose_error(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(camera position error in mm, rotation error in degrees)."""
    c = -T[:3, :3].T @ T[:3, 3]
    c0 = -T_true[:3, :3].T @ T_true[:3, 3]
    ang = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(T[:3, :3].T @ T_true[:3, :3]) - 1) / 2))))
    return float(np.linalg.norm(c - c0)), ang


def serve_target_camera(head_position, spec, ext: str = ".png"):
    """A local HTTP snapshot camera (no physical camera here) that renders the printed target
    as the true head camera sees it from `head_position()` at the moment of the request, so a
    photo is only right if the printer really moved there. Returns (server, positions shot)."""
    import threading
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    true = true_camera()
    tex = cal.target_texture(spec)
    shots = []
    ctype = "image/png" if ext == ".png" else "image/jpeg"

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self):
            pos = tuple(head_position())
            shots.append(pos)
            img = cal.render_target_view(true, spec, pos, texture=tex, seed=len(shots))
            ok, buf = cv2.imencode(ext, img, [cv2.IMWRITE_JPEG_QUALITY, 95] if ext != ".png" else [])
            self.send_response(200)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(buf)))
            self.end_headers()
            self.wfile.write(buf.tobytes())

        def log_message(self, *a):
            pass

    srv = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv, shots
