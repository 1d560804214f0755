"""Capture poses over the target, and the poses document that carries them between the steps."""
from __future__ import annotations

import json
import math
from typing import Sequence

import numpy as np

from ...errors import CalibrationError
from ..camera import CameraModel, Pose
from .target import TargetSpec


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
