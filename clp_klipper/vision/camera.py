"""The head camera's model: intrinsics, the camera-from-nozzle transform, projection.

Frames (the paper's): B the bed / G-code frame, N the nozzle frame (bed axes,
origin at the nozzle tip), C the camera frame (OpenCV: x right, y down, z
forward). With the nozzle at G-code position n, T_NB is a pure translation by
-n, and T_CB = T_CN . T_NB maps bed points into the camera.

The calibration YAML keys `image_size`, `camera_matrix`, `dist_coeffs`,
`T_camera_nozzle` are an interface other tools read and write: keep them.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import cv2
import numpy as np
import yaml

from ..errors import CalibrationError

Pose = tuple[float, float, float]  # nozzle X, Y, Z in the G-code frame (mm)


def look_down_T_CN(offset_xyz: Sequence[float], tilt_deg: float = 0.0, tilt_axis: str = "x") -> np.ndarray:
    """T_CN for a camera at `offset_xyz` (nozzle frame, mm) looking down at the bed,
    optionally tilted by `tilt_deg` about the camera's x (or y) axis."""
    # Straight down: x_c = x_n, y_c = -y_n, z_c = -z_n (right-handed, det = +1).
    R = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    if tilt_deg:
        a = math.radians(tilt_deg)
        c, s = math.cos(a), math.sin(a)
        Rt = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) if tilt_axis == "x" else np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        R = Rt @ R
    c_n = np.asarray(offset_xyz, dtype=float)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ c_n
    return T


@dataclass
class CameraModel:
    image_size: tuple[int, int]            # width, height (px)
    camera_matrix: np.ndarray              # 3x3
    dist_coeffs: np.ndarray                # (5,) OpenCV order k1 k2 p1 p2 k3
    T_camera_nozzle: np.ndarray            # 4x4, mm
    extra: dict = field(default_factory=dict)  # other keys of the file, kept on save
    source: str | None = None

    def capture_pose_for(self, boxes, bed_box=None, lift: float = 1.0):
        """One nozzle XY from which this camera sees every box (vision.pose.common_capture_pose),
        for callers below vision (gcode.wipe) that hold a CameraModel but may not import vision:
        `bed_box` is (xmin, ymin, xmax, ymax) or None."""
        from ..ports import BedLimits
        from .pose import common_capture_pose
        limits = BedLimits(*bed_box, 1e9) if bed_box is not None else None
        return common_capture_pose(boxes, self, limits, lift)

    # ---- construction -------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict, source: str | None = None) -> "CameraModel":
        where = f"{source}: " if source else ""
        try:
            w, h = (int(v) for v in d["image_size"])
            K = np.asarray(d["camera_matrix"], dtype=float).reshape(3, 3)
            dist = np.asarray(d.get("dist_coeffs", [0, 0, 0, 0, 0]), dtype=float).ravel()
            T = np.asarray(d["T_camera_nozzle"], dtype=float).reshape(4, 4)
        except KeyError as exc:
            raise CalibrationError(f"{where}missing key {exc.args[0]!r} (needs image_size, camera_matrix, dist_coeffs, T_camera_nozzle)") from None
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"{where}malformed calibration value: {exc}") from None
        if w <= 0 or h <= 0:
            raise CalibrationError(f"{where}image_size must be positive, got {w}x{h}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1 or K[1, 0] or K[2, 0] or K[2, 1]:
            raise CalibrationError(f"{where}camera_matrix must be [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
        if dist.size not in (4, 5, 8, 12, 14):
            raise CalibrationError(f"{where}dist_coeffs must have 4, 5, 8, 12 or 14 values, got {dist.size}")
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or abs(np.linalg.det(R) - 1) > 1e-4 or not np.allclose(T[3], [0, 0, 0, 1]):
            raise CalibrationError(f"{where}T_camera_nozzle is not a rigid transform (rotation must be orthonormal, last row 0 0 0 1)")
        extra = {k: v for k, v in d.items() if k not in ("image_size", "camera_matrix", "dist_coeffs", "T_camera_nozzle")}
        return cls((w, h), K, dist, T, extra, source)

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> "CameraModel":
        path = os.path.expanduser(os.fspath(path))
        try:
            with open(path, "r", encoding="utf-8") as fh:
                d = yaml.safe_load(fh)
        except FileNotFoundError:
            raise CalibrationError(f"calibration file {path} not found: run `clp calibrate` or copy config/camera.example.yaml") from None
        except yaml.YAMLError as exc:
            raise CalibrationError(f"{path}: not valid YAML: {exc}") from None
        if not isinstance(d, dict):
            raise CalibrationError(f"{path}: expected a mapping of calibration keys")
        return cls.from_dict(d, source=path)

    def to_dict(self) -> dict:
        d = dict(self.extra)
        d.update(
            image_size=[int(self.image_size[0]), int(self.image_size[1])],
            camera_matrix=np.asarray(self.camera_matrix, float).round(6).tolist(),
            dist_coeffs=np.asarray(self.dist_coeffs, float).round(8).tolist(),
            T_camera_nozzle=np.asarray(self.T_camera_nozzle, float).round(6).tolist(),
        )
        return d

    def save(self, path: str | os.PathLike) -> None:
        """Write atomically (a crash never leaves half a calibration)."""
        path = os.fspath(path)
        tmp = f"{path}.tmp{os.getpid()}"
        with open(tmp, "w", encoding="utf-8") as fh:
            yaml.safe_dump(self.to_dict(), fh, default_flow_style=None, sort_keys=False)
        os.replace(tmp, path)

    @classmethod
    def example(cls, tilt_deg: float = 0.0) -> "CameraModel":
        """The paper-like head camera (config/camera.example.yaml): 35.8 px/mm on a layer 1 mm below the nozzle."""
        f = 35.8 * 56.0
        K = np.array([[f, 0, 1920.0], [0, f, 1080.0], [0, 0, 1]])
        return cls((3840, 2160), K, np.zeros(5), look_down_T_CN((0.0, -40.0, 55.0), tilt_deg))

    # ---- geometry -----------------------------------------------------
    @property
    def width(self) -> int:
        return self.image_size[0]

    @property
    def height(self) -> int:
        return self.image_size[1]

    def T_camera_bed(self, nozzle: Pose) -> np.ndarray:
        T_NB = np.eye(4)
        T_NB[:3, 3] = -np.asarray(nozzle, dtype=float)
        return self.T_camera_nozzle @ T_NB

    def camera_position_bed(self, nozzle: Pose) -> np.ndarray:
        T = self.T_camera_bed(nozzle)
        return -T[:3, :3].T @ T[:3, 3]

    def project(self, points_bed: np.ndarray, nozzle: Pose) -> np.ndarray:
        """Bed points (N, 3) -> pixels (N, 2), with distortion (cv2.projectPoints)."""
        pts = np.asarray(points_bed, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return np.zeros((0, 2))
        T = self.T_camera_bed(nozzle)
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        px, _ = cv2.projectPoints(pts, rvec, T[:3, 3], self.camera_matrix, self.dist_coeffs)
        return px.reshape(-1, 2)

    def project_xy(self, points_xy: np.ndarray, z: float, nozzle: Pose) -> np.ndarray:
        p = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        return self.project(np.column_stack([p, np.full(len(p), z)]), nozzle)

    def pixel_to_bed(self, pixels: np.ndarray, nozzle: Pose, z: float) -> np.ndarray:
        """Pixels (N, 2) -> bed XY (N, 2) on the plane Z = z (undistort, then ray-plane)."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if px.shape[0] == 0:
            return np.zeros((0, 2))
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        norm = cv2.undistortPoints(px, self.camera_matrix, self.dist_coeffs, None, None, criteria=crit).reshape(-1, 2)
        rays_c = np.column_stack([norm, np.ones(len(norm))])
        T = self.T_camera_bed(nozzle)
        R, t = T[:3, :3], T[:3, 3]
        origin = -R.T @ t                       # camera centre in bed frame
        dirs = rays_c @ R                       # R.T @ ray for each row
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (z - origin[2]) / dirs[:, 2]
        pts = origin[None, :] + s[:, None] * dirs
        return pts[:, :2]

    def px_per_mm(self, nozzle: Pose, z: float, at_xy: Sequence[float] | None = None) -> float:
        """Spatial resolution on the plane Z = z, near `at_xy` (default: where the optical axis meets it)."""
        if at_xy is None:
            at_xy = self.pixel_to_bed(self.camera_matrix[:2, 2][None, :], nozzle, z)[0]
        x, y = float(at_xy[0]), float(at_xy[1])
        d = 0.5
        p = self.project(np.array([[x - d, y, z], [x + d, y, z], [x, y - d, z], [x, y + d, z]]), nozzle)
        sx = np.linalg.norm(p[1] - p[0]) / (2 * d)
        sy = np.linalg.norm(p[3] - p[2]) / (2 * d)
        return float(math.sqrt(sx * sy))

    def footprint(self, nozzle: Pose, z: float, margin_px: float = 0.0) -> np.ndarray:
        """The image's rectangle (less a margin) on the plane Z = z, as a (4, 2) bed polygon."""
        w, h, m = self.width, self.height, margin_px
        corners = np.array([[m, m], [w - m, m], [w - m, h - m], [m, h - m]], dtype=float)
        return self.pixel_to_bed(corners, nozzle, z)

    def axis_hit_offset(self, lift: float) -> np.ndarray:
        """Where the optical axis meets a plane `lift` mm below the nozzle tip, in the nozzle frame (XY)."""
        return self.pixel_to_bed(self.camera_matrix[:2, 2][None, :], (0.0, 0.0, lift), 0.0)[0]

    def sees(self, points_bed: np.ndarray, nozzle: Pose, margin_px: float = 0.0) -> bool:
        px = self.project(points_bed, nozzle)
        T = self.T_camera_bed(nozzle)
        depth = (np.asarray(points_bed, float).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3])[:, 2]
        w, h, m = self.width, self.height, margin_px
        return bool(np.all(depth > 0) and np.all((px[:, 0] >= m) & (px[:, 0] <= w - m) & (px[:, 1] >= m) & (px[:, 1] <= h - m)))
