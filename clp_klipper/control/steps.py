"""The controller's pure steps: capture pose, its moves, frame checks, and the thin
adapters onto the G-code and vision cores (detect, iron). Data in, data out."""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from ..errors import ClpError
from ..gcode.model import Layer, PrintFile
from ..vision.camera import CameraModel
from .ports import BedLimits

Pose = tuple[float, float, float]


def _fmt(v: float) -> str:
    return f"{v:.3f}".rstrip("0").rstrip(".") if v == v else "0"


def layer_bbox(layer: Layer) -> tuple[float, float, float, float] | None:
    pts = [lp.points for lp in layer.loops if len(lp.points)]
    if pts:
        allp = np.vstack(pts)
        return float(allp[:, 0].min()), float(allp[:, 1].min()), float(allp[:, 0].max()), float(allp[:, 1].max())
    return layer.bbox


def capture_pose(layer: Layer, cal: CameraModel, bed: BedLimits | None, lift: float,
                 current: Sequence[float] | None = None) -> Pose:
    """Nozzle position at which the camera sees the layer: the vision core's capture pose
    when available, else the optical axis on the centre of the layer's outline, `lift`
    above the layer, kept inside the bed."""
    bb = layer_bbox(layer)
    if bb is not None:
        try:
            from ..vision.pose import capture_pose as vision_capture_pose
        except ImportError:
            vision_capture_pose = None
        if vision_capture_pose is not None and lift > 0:
            p = vision_capture_pose(bb, layer.z, cal, bed=bed, lift=lift)
            return (float(p[0]), float(p[1]), float(p[2]))
    cx, cy = ((bb[0] + bb[2]) / 2, (bb[1] + bb[3]) / 2) if bb else (current[0], current[1]) if current else (0.0, 0.0)
    off = cal.axis_hit_offset(lift)
    x, y = cx - float(off[0]), cy - float(off[1])
    if bed is not None:
        x = min(max(x, bed.xmin), bed.xmax)
        y = min(max(y, bed.ymin), bed.ymax)
    z = layer.z + lift
    if bed is not None:
        z = min(z, bed.zmax)
    return (x, y, z)


def capture_views(layer: Layer, cal: CameraModel, bed: BedLimits | None, lift: float,
                  current: Sequence[float] | None = None):
    """(plan, poses): one capture pose, or the vision core's tiling when the layer is larger
    than one usable frame (plan is then its CapturePlan, for merging the views)."""
    bb = layer_bbox(layer)
    pose = capture_pose(layer, cal, bed, lift, current)
    if bb is None or lift <= 0 or _fits(cal, pose, layer.z, bb):
        return None, [pose]          # the usual case, decided cheaply (the plan bisects the frame)
    if bb is not None and lift > 0:
        try:
            from ..vision.pose import plan_capture
        except ImportError:
            plan_capture = None
        if plan_capture is not None:
            try:
                plan = plan_capture(bb, layer.z, cal, bed=bed, lift=lift)
            except ValueError:
                plan = None
            if plan is not None and len(plan.views) > 1:
                return plan, [tuple(float(v) for v in view.nozzle) for view in plan.views]
    return None, [pose]


def _fits(cal: CameraModel, pose: Pose, z: float, bb, margin_px: float = 48.0) -> bool:
    """The layer's box is inside the frame (less the pose planner's margin) at `pose`."""
    pts = np.array([[bb[0], bb[1], z], [bb[2], bb[1], z], [bb[2], bb[3], z], [bb[0], bb[3], z]])
    return cal.sees(pts, pose, margin_px=margin_px)


def wipe_start_pose(start, layer: Layer, cal: CameraModel, bed: BedLimits | None, lift: float) -> Pose | None:
    """The capture pose over the wipe's start `start` (x, y), `lift` above the layer, when the
    camera sees the whole layer from there and it is on the bed; else None (the usual pose)."""
    if start is None or lift <= 0:
        return None
    try:
        x, y = float(start[0]), float(start[1])
    except (TypeError, ValueError, IndexError):
        return None
    if not (math.isfinite(x) and math.isfinite(y)) or (bed is not None and not bed.contains(x, y)):
        return None
    z = layer.z + lift
    if bed is not None and z > bed.zmax:
        return None
    bb = layer_bbox(layer)
    if bb is None or not _fits(cal, (x, y, z), layer.z, bb):
        return None
    return (x, y, z)


def stay_gcode(layer: Layer) -> str:
    """The file's modes and feedrate, the nozzle left where it is (over the wipe's start, above
    the layer): what the end of a layer captured from the wipe's start sends instead of the way back."""
    return "\n".join(["G90"] + _file_modes(layer))


def _file_modes(layer: Layer) -> list[str]:
    """The layer end's modes and feedrate, after our own G90 (which also resets Marlin's relative E)."""
    st = layer.end_state
    lines = []
    if not st.absolute_xyz:
        lines.append("G91")
    if st.e_mode_declared or not st.absolute_e:
        lines.append("M82" if st.absolute_e else "M83")
    if st.f:
        lines.append(f"G1 F{_fmt(st.f)}")
    return lines


def merge_views(plan, detections):
    from ..vision.pose import merge_tiles
    return merge_tiles(plan, detections)


def move_gcode(pose: Pose, current: Sequence[float] | None, speed_mm_s: float) -> str:
    """To the capture pose: rising while travelling when it is higher; else XY first, then
    down to it (never below the pose, which is above the layer)."""
    f = _fmt(speed_mm_s * 60)
    fz = _fmt(min(speed_mm_s, 15.0) * 60)
    x, y, z = pose
    lines = ["G90"]
    if current is not None and current[2] is not None and current[2] > z:
        lines += [f"G1 X{_fmt(x)} Y{_fmt(y)} F{f}", f"G1 Z{_fmt(z)} F{fz}"]
    else:  # up first, straight off the layer (a diagonal would drag the nozzle over it), then across
        lines += [f"G1 Z{_fmt(z)} F{fz}", f"G1 X{_fmt(x)} Y{_fmt(y)} F{f}"]
    return "\n".join(lines)


def return_gcode(position: Sequence[float], pose: Pose, layer: Layer, speed_mm_s: float) -> str:
    """Back to where the print was held, then the file's modes and feedrate
    (G90 also resets Marlin's relative E, hence M82/M83)."""
    f = _fmt(speed_mm_s * 60)
    fz = _fmt(min(speed_mm_s, 15.0) * 60)
    x, y, z = position
    safe = max(pose[2], z)
    lines = ["G90", f"G1 Z{_fmt(safe)} F{fz}", f"G1 X{_fmt(x)} Y{_fmt(y)} F{f}", f"G1 Z{_fmt(z)} F{fz}"]
    return "\n".join(lines + _file_modes(layer))


def frame_problem(frame: Any, cal: CameraModel) -> str | None:
    """Why a frame cannot be judged, or None."""
    if frame is None:
        return "the camera returned no frame"
    if not isinstance(frame, np.ndarray) or frame.ndim not in (2, 3) or frame.size == 0:
        return f"not an image ({type(frame).__name__})"
    h, w = frame.shape[:2]
    if (w, h) != tuple(cal.image_size):
        return f"frame is {w}x{h}, the calibration is for {cal.image_size[0]}x{cal.image_size[1]}"
    sample = frame[:: max(1, h // 64), :: max(1, w // 64)]
    if float(sample.max()) < 16:
        return "black frame (lights off or lens covered?)"
    if float(sample.std()) < 0.5:
        return "uniform frame (nothing in view?)"
    return None


def coverage_moves(pf, layer: Layer, excluded=()) -> dict:
    """The layer's extruding moves, excluded objects left out: where its lines were laid."""
    from ..gcode.moves import EXTRUDE, layer_moves
    m = layer_moves(pf, layer)
    keep = m.kind == EXTRUDE
    if excluded and len(m):
        gone = {str(o).lower() for o in excluded}
        keep &= np.array([o is None or str(o).lower() not in gone for o in m.object], bool)
    return {k: getattr(m, k)[keep] for k in ("x0", "y0", "x1", "y1", "e")}


def run_detect(frame, loops, z, cal, pose, settings, excluded=(), coverage=None, layer_height=0.2,
               filament_diameter=1.75):
    from ..vision.detect import detect
    return detect(frame, loops, z, cal, pose, settings, excluded=tuple(excluded or ()), coverage=coverage,
                  layer_height=layer_height, filament_diameter=filament_diameter)


def _get(obj, *names, default=None):
    for n in names:
        if isinstance(obj, dict) and n in obj:
            return obj[n]
        if hasattr(obj, n):
            return getattr(obj, n)
    return default


def defects_of(det) -> tuple[int, list[dict]]:
    """(count, [{x_mm, y_mm, area_mm2}]) from the vision core's Detection."""
    items = _get(det, "defects", default=None) or []
    out = []
    for d in items:
        x, y = _get(d, "x_mm", default=None), _get(d, "y_mm", default=None)
        if x is None:
            c = _get(d, "center_mm", "xy_mm", "bed_xy", default=None)
            if c is not None:
                x, y = c[0], c[1]
        area = _get(d, "area_mm2", default=None)
        out.append({"x_mm": None if x is None else round(float(x), 3), "y_mm": None if y is None else round(float(y), 3),
                    "area_mm2": None if area is None else round(float(area), 4)})
    if _get(det, "judged", default=True) is False:
        raise ValueError(f"detection could not judge the frame: {_get(det, 'quality', default='bad frame')}")
    count = _get(det, "count", default=None)
    return (int(count) if count is not None else len(out)), out


def outline_of(pf: PrintFile, max_points: int = 400) -> list[list[list[float]]]:
    """The loops of the widest layer (the part's silhouette), decimated, for the report's heatmap."""
    best, area = None, -1.0
    for lay in pf.layers:
        bb = layer_bbox(lay) if lay.loops else None
        if bb and (bb[2] - bb[0]) * (bb[3] - bb[1]) > area:
            best, area = lay, (bb[2] - bb[0]) * (bb[3] - bb[1])
    if best is None:
        return []
    out = []
    for lp in best.loops:
        pts = np.asarray(lp.points, float)
        step = max(1, len(pts) // max_points)
        out.append(np.round(pts[::step], 2).tolist())
    return out


def iron_gcode(pf: PrintFile, layer_index: int, flow: float, speed: float, excluded, bed: BedLimits | None,
               points, margin: float) -> str:
    from ..gcode.iron import iron_layer
    return iron_layer(pf, layer_index, flow=flow, speed=speed, excluded=excluded, bed=bed, points=points, margin=margin)


def roi_of(det, frame, cal: CameraModel, layer: Layer | None, pose, margin_px: int = 24):
    """The frame's region of interest: the detection's ROI, else the projected outline's box."""
    roi = _get(det, "roi", "roi_px", default=None)
    if roi is not None and len(roi) == 4:
        x0, y0, x1, y1 = (float(v) for v in roi)
        return (x0 - margin_px, y0 - margin_px, x1 + margin_px, y1 + margin_px)
    if layer is None or pose is None or not layer.loops:
        return None
    pts = np.vstack([lp.points for lp in layer.loops])
    px = cal.project_xy(pts, layer.z, tuple(pose))
    if not np.all(np.isfinite(px)):
        return None
    return (px[:, 0].min() - margin_px, px[:, 1].min() - margin_px, px[:, 0].max() + margin_px, px[:, 1].max() + margin_px)
