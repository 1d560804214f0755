"""Synthetic views (tests, benchmarks, demos): a known camera looking at a known plane."""
from __future__ import annotations

import cv2
import numpy as np

from ..camera import CameraModel, Pose
from .board import BoardSpec, board_image
from .target import TargetSpec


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
