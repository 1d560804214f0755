"""The check overlay: the target's outlines projected onto a photo with the solved camera."""
from __future__ import annotations

from typing import Iterable, Sequence

import cv2
import numpy as np

from ..camera import CameraModel, Pose
from .blobs import find_target
from .pnp import scale_hint, centroid_bias
from .target import TargetSpec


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
    hint = scale_hint(model, nozzle, spec.z_top)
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
