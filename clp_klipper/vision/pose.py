"""The capture pose: where the nozzle goes so the head camera sees a layer.

The camera rides on the head, so what it sees depends only on where the
nozzle is relative to the layer: the view's footprint on the layer plane is a
fixed polygon in nozzle-relative coordinates (for a given lift). The pose
puts the layer's bounding box in the middle of that footprint, with the nozzle
`lift` mm above the layer (never lower), inside the bed limits. A layer larger
than one usable view is tiled: each tile *owns* a cell of the bounding box and
sees its cell plus an overlap, so a defect cut by one frame's edge is whole in
the frame of the cell that owns its centroid; `merge_tiles` keeps each defect
once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from ..ports import BedLimits
from ..gcode.model import BBox
from .camera import CameraModel, Pose

DEFAULT_LIFT = 1.0        # mm above the layer top (the paper's camera: ~56 mm above the layer)
DEFAULT_MARGIN_PX = 48    # keep the layer this far from the frame edge (room for calibration error)


@dataclass(frozen=True)
class CaptureView:
    """One capture: the nozzle pose and the part of the layer (bed mm) this frame owns."""

    nozzle: Pose
    cell: BBox                 # defects whose bed centroid lies here belong to this frame (half-open on max sides)
    sees_cell: bool = True     # the whole cell (plus overlap) is inside the frame at this pose

    def owns(self, x: float, y: float, last_x: bool = True, last_y: bool = True) -> bool:
        x0, y0, x1, y1 = self.cell
        in_x = x0 <= x < x1 or (last_x and x == x1)
        in_y = y0 <= y < y1 or (last_y and y == y1)
        return in_x and in_y


@dataclass(frozen=True)
class CapturePlan:
    views: list[CaptureView]
    bbox: BBox
    z: float
    lift: float

    @property
    def complete(self) -> bool:
        """Every part of the layer is inside some frame."""
        return all(v.sees_cell for v in self.views)


def usable_rect(camera: CameraModel, lift: float, margin_px: float = DEFAULT_MARGIN_PX) -> BBox:
    """The largest axis-aligned rectangle (nozzle-relative mm, on the plane `lift` below the
    nozzle) centred where the optical axis meets that plane and inside the frame less a margin."""
    poly = camera.footprint((0.0, 0.0, lift), 0.0, margin_px=margin_px)
    if not np.all(np.isfinite(poly)):
        raise ValueError("the camera does not see the layer plane (looking away from the bed?)")
    c = camera.axis_hit_offset(lift)
    hx = float(np.ptp(poly[:, 0])) / 2
    hy = float(np.ptp(poly[:, 1])) / 2
    lo, hi = 0.0, 1.0                   # footprint is convex: bisect the scale of the corners
    for _ in range(40):
        s = (lo + hi) / 2
        if _rect_inside(poly, c, s * hx, s * hy):
            lo = s
        else:
            hi = s
    return (c[0] - lo * hx, c[1] - lo * hy, c[0] + lo * hx, c[1] + lo * hy)


def _rect_inside(poly: np.ndarray, c: np.ndarray, hx: float, hy: float) -> bool:
    corners = np.array([[c[0] - hx, c[1] - hy], [c[0] + hx, c[1] - hy], [c[0] + hx, c[1] + hy], [c[0] - hx, c[1] + hy]])
    n = len(poly)
    signs = []
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        cross = (b[0] - a[0]) * (corners[:, 1] - a[1]) - (b[1] - a[1]) * (corners[:, 0] - a[0])
        signs.append(cross)
    s = np.array(signs)
    return bool(np.all(s >= 0) or np.all(s <= 0))


def _clamp_nozzle(x: float, y: float, z: float, bed: BedLimits | None) -> tuple[Pose, bool]:
    if bed is None:
        return (x, y, z), False
    cx = min(max(x, bed.xmin), bed.xmax)
    cy = min(max(y, bed.ymin), bed.ymax)
    cz = min(z, bed.zmax)
    return (cx, cy, cz), (cx, cy, cz) != (x, y, z)


def capture_pose(bbox: BBox, z: float, camera: CameraModel, bed: BedLimits | None = None,
                 lift: float = DEFAULT_LIFT) -> Pose:
    """The nozzle position that centres `bbox` (on the plane Z = z) in the frame, inside `bed`."""
    if lift <= 0:
        raise ValueError("the capture lift must be > 0 (the nozzle never goes down into the part)")
    off = camera.axis_hit_offset(lift)
    cx, cy = (bbox[0] + bbox[2]) / 2, (bbox[1] + bbox[3]) / 2
    pose, _ = _clamp_nozzle(cx - off[0], cy - off[1], z + lift, bed)
    return pose


def plan_capture(bbox: BBox, z: float, camera: CameraModel, bed: BedLimits | None = None,
                 lift: float = DEFAULT_LIFT, margin_px: float = DEFAULT_MARGIN_PX,
                 overlap_mm: float = 9.0) -> CapturePlan:
    """One view when the layer fits the frame, else a grid of views tiling it.

    `overlap_mm` should be at least the largest defect (20 x nozzle = 8 mm by default)
    so every defect is whole in the frame that owns it."""
    if lift <= 0:
        raise ValueError("the capture lift must be > 0 (the nozzle never goes down into the part)")
    rx0, ry0, rx1, ry1 = usable_rect(camera, lift, margin_px)
    rw, rh = rx1 - rx0, ry1 - ry0
    bw, bh = bbox[2] - bbox[0], bbox[3] - bbox[1]
    if bw <= rw and bh <= rh:
        nx = ny = 1
    else:
        cw, ch = rw - overlap_mm, rh - overlap_mm
        if cw <= 0 or ch <= 0:
            raise ValueError(f"the frame ({rw:.1f} x {rh:.1f} mm usable) is smaller than the tile overlap {overlap_mm} mm")
        nx = max(1, math.ceil(bw / cw)) if bw > rw else 1
        ny = max(1, math.ceil(bh / ch)) if bh > rh else 1
    views = []
    rcx, rcy = (rx0 + rx1) / 2, (ry0 + ry1) / 2
    for j in range(ny):
        for i in range(nx):
            cell = (bbox[0] + bw * i / nx, bbox[1] + bh * j / ny, bbox[0] + bw * (i + 1) / nx, bbox[1] + bh * (j + 1) / ny)
            ccx, ccy = (cell[0] + cell[2]) / 2, (cell[1] + cell[3]) / 2
            pose, clamped = _clamp_nozzle(ccx - rcx, ccy - rcy, z + lift, bed)
            sees = True
            if clamped:
                pad = overlap_mm / 2 if nx * ny > 1 else 0.0
                sees = _sees_box(camera, pose, z, (cell[0] - pad, cell[1] - pad, cell[2] + pad, cell[3] + pad), margin_px)
            views.append(CaptureView(pose, cell, sees))
    return CapturePlan(views, tuple(bbox), z, lift)


def _sees_box(camera: CameraModel, pose: Pose, z: float, box: BBox, margin_px: float) -> bool:
    pts = np.array([[box[0], box[1], z], [box[2], box[1], z], [box[2], box[3], z], [box[0], box[3], z]])
    return camera.sees(pts, pose, margin_px)


def merge_tiles(plan: CapturePlan, detections: Sequence):
    """Merge per-view Detections (same order as plan.views) into one Detection for the layer.

    A defect is kept only by the view whose cell holds its bed centroid; a defect seen by two
    views whose boxes still overlap in bed mm (cut by a frame edge) is kept once, the larger."""
    if len(detections) != len(plan.views):
        raise ValueError(f"{len(detections)} detections for {len(plan.views)} views")
    if len(detections) == 1:
        return detections[0]
    xs = sorted({v.cell[2] for v in plan.views})
    ys = sorted({v.cell[3] for v in plan.views})
    kept = []
    for k, (view, det) in enumerate(zip(plan.views, detections)):
        last_x, last_y = view.cell[2] == xs[-1], view.cell[3] == ys[-1]
        for d in det.defects:
            if view.owns(d.x_mm, d.y_mm, last_x, last_y):
                kept.append((k, d))
    kept.sort(key=lambda kd: -kd[1].area_mm2)
    chosen: list = []
    for k, d in kept:
        if not any(k != k2 and _boxes_overlap(d.bbox_mm, u.bbox_mm) for k2, u in chosen):
            chosen.append((k, d))
    unique = [d for _, d in chosen]
    gaps = []
    for view, det in zip(plan.views, detections):       # a gap is kept by the view owning its centre
        last_x, last_y = view.cell[2] == xs[-1], view.cell[3] == ys[-1]
        gaps += [g for g in (getattr(det, "gaps", None) or []) if view.owns(g.x_mm, g.y_mm, last_x, last_y)]
    # A layer-level finding (grooves along the lines) is one per layer: the worst view's.
    unders = [u for u in (getattr(det, "underextrusion", None) for det in detections) if u is not None]
    under = max(unders, key=lambda u: (u.weight, u.depth)) if unders else None
    judged = all(det.judged for det in detections)
    bad = [det.quality for det in detections if not det.judged]
    first = detections[0]
    regs = [getattr(det, "registration", None) for det in detections]
    reg = None
    if any(regs):
        reg = dict(next(r for r in regs if r))
        reg["views"] = [r for r in regs]
    return replace(
        first,
        count=len(unique) + sum(g.weight for g in gaps) + (under.weight if under is not None else 0) if judged else None,
        underextrusion=under,
        defects=unique,
        gaps=gaps,
        holes=len(unique) if judged else None,
        judged=judged,
        quality="ok" if judged else bad[0],
        elapsed_ms=sum(det.elapsed_ms for det in detections),
        views=len(detections),
        registration=reg,
    )


def _boxes_overlap(a: BBox, b: BBox) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def common_capture_pose(boxes: Sequence[BBox], camera: CameraModel, bed: BedLimits | None = None,
                        lift: float = DEFAULT_LIFT, margin_px: float = DEFAULT_MARGIN_PX,
                        ) -> tuple[tuple[float, float] | None, str | None]:
    """One nozzle XY from which the camera sees every layer's box (each at its own Z, the
    nozzle `lift` above it): the pose that centres the boxes' union. Returns (xy, None), or
    (None, why not) when one view cannot hold them or the pose is off the bed.

    The view is the same for every layer relative to the layer's plane (the nozzle is always
    `lift` above it), so all boxes are checked on one plane."""
    if lift <= 0:
        raise ValueError("the capture lift must be > 0 (the nozzle never goes down into the part)")
    boxes = [tuple(float(v) for v in b) for b in boxes if b is not None]
    if not boxes:
        return None, "no layer outlines to look at"
    u = (min(b[0] for b in boxes), min(b[1] for b in boxes), max(b[2] for b in boxes), max(b[3] for b in boxes))
    off = camera.axis_hit_offset(lift)
    x, y = (u[0] + u[2]) / 2 - float(off[0]), (u[1] + u[3]) / 2 - float(off[1])
    rx0, ry0, rx1, ry1 = usable_rect(camera, lift, margin_px)
    big = [b for b in boxes if b[2] - b[0] > rx1 - rx0 or b[3] - b[1] > ry1 - ry0]
    if big:
        b = max(big, key=lambda b: (b[2] - b[0]) * (b[3] - b[1]))
        return None, (f"the part ({b[2] - b[0]:.1f} x {b[3] - b[1]:.1f} mm) is wider than the camera's view "
                      f"({rx1 - rx0:.1f} x {ry1 - ry0:.1f} mm usable): its layers are tiled")
    pts = np.array([[bx, by, 0.0] for b in boxes for bx, by in ((b[0], b[1]), (b[2], b[1]), (b[2], b[3]), (b[0], b[3]))])
    if not camera.sees(pts, (x, y, lift), margin_px):
        return None, (f"the layers' outlines spread over {u[2] - u[0]:.1f} x {u[3] - u[1]:.1f} mm, "
                      "more than one view holds")
    if bed is not None and not bed.contains(x, y):
        return None, (f"the capture pose X{x:.1f} Y{y:.1f} is off the bed (X {bed.xmin:g}..{bed.xmax:g}, "
                      f"Y {bed.ymin:g}..{bed.ymax:g}): the part is near the bed edge")
    return (round(x, 3), round(y, 3)), None
