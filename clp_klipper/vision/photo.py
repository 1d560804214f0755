"""A photo without a head calibration: a camera looking straight down at a known scale.

For a user trying one photo (a phone on the printer's lid, a microscope close-up) and for
measuring the detector on real photos: the photo is modelled as taken by an ideal camera
looking straight down at the layer plane, `px_per_mm` pixels per millimetre, no distortion.
The bed frame is then the photo's own, in millimetres: x = (u - cx) / s, y = -(v - cy) / s
(image y down, bed y up, as the head camera sees the bed), on the plane z = 0.

The layer to judge is either a region of the photo (a pixel polygon, or the whole frame
inset a little) or a G-code layer placed on the photo by registration (vision/register.py).
Pure: arrays in, data out.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ..gcode.model import Loop
from .camera import CameraModel, Pose, look_down_T_CN

PHOTO_Z = 0.0            # the layer plane of a photo
PHOTO_DISTANCE = 100.0   # the model camera's distance to the layer (mm); only its ratio with f matters


def photo_camera(width: int, height: int, px_per_mm: float) -> tuple[CameraModel, Pose, float]:
    """(camera, nozzle pose, layer z) for a `width` x `height` photo at `px_per_mm` on the layer."""
    if not (width > 0 and height > 0):
        raise ValueError(f"photo size must be positive, got {width}x{height}")
    if not 0.5 <= px_per_mm <= 2000:
        raise ValueError(f"px_per_mm must be 0.5..2000, got {px_per_mm}")
    f = float(px_per_mm) * PHOTO_DISTANCE
    K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    lift = 1.0
    cam = CameraModel((int(width), int(height)), K, np.zeros(5), look_down_T_CN((0.0, 0.0, PHOTO_DISTANCE - lift)),
                      {"model": "photo, straight down", "px_per_mm": float(px_per_mm)})
    return cam, (0.0, 0.0, PHOTO_Z + lift), PHOTO_Z


def px_to_mm(points_px: np.ndarray, size: tuple[int, int], px_per_mm: float) -> np.ndarray:
    """Photo pixels (N, 2) -> layer-plane mm in the photo's bed frame."""
    p = np.asarray(points_px, float).reshape(-1, 2)
    w, h = size
    return np.column_stack([(p[:, 0] - w / 2.0) / px_per_mm, -(p[:, 1] - h / 2.0) / px_per_mm])


def mm_to_px(points_mm: np.ndarray, size: tuple[int, int], px_per_mm: float) -> np.ndarray:
    p = np.asarray(points_mm, float).reshape(-1, 2)
    w, h = size
    return np.column_stack([p[:, 0] * px_per_mm + w / 2.0, -p[:, 1] * px_per_mm + h / 2.0])


def region_loops(polygons_px: Sequence[np.ndarray], size: tuple[int, int], px_per_mm: float) -> list[Loop]:
    """Pixel polygons (outer outlines and holes alike: they are XORed) -> layer loops in mm."""
    out = []
    for poly in polygons_px:
        p = np.asarray(poly, float).reshape(-1, 2)
        if len(p) >= 3:
            out.append(Loop(px_to_mm(p, size, px_per_mm)))
    if not out:
        raise ValueError("the region needs at least one polygon of 3 or more points")
    return out


def frame_region(size: tuple[int, int], inset_px: float | None = None) -> list[np.ndarray]:
    """The whole photo as the layer, inset by `inset_px` (default none). The layer runs on past
    the frame, so the frame's edge is no wall: no margin is taken from it, and a pore cut by it
    is judged on the part in view (segment._open_sides)."""
    w, h = size
    m = 0.0 if inset_px is None else float(inset_px)
    if 2 * m >= min(w, h):
        raise ValueError(f"inset {m} px leaves nothing of a {w}x{h} photo")
    return [np.array([[m, m], [w - m, m], [w - m, h - m], [m, h - m]], float)]


def parse_polygon(text: str) -> np.ndarray:
    """'x1,y1 x2,y2 x3,y3 ...' (pixels) -> (N, 2) array; at least 3 points."""
    pts = []
    for tok in text.replace(";", " ").split():
        xy = tok.split(",")
        if len(xy) != 2:
            raise ValueError(f"polygon point {tok!r} is not X,Y")
        pts.append((float(xy[0]), float(xy[1])))
    if len(pts) < 3:
        raise ValueError("a polygon needs at least 3 points 'x1,y1 x2,y2 x3,y3'")
    return np.array(pts, float)
