"""Segment the newest layer in a frame (the paper's method, cropped first).

Each external-perimeter loop of the layer is projected into the image with the
camera model at the capture pose, filled as a mask, and the masks are XORed:
the outline minus its holes, nested walls right. The result is eroded by a
margin so the dark seam along the walls (and a little calibration error) is
not counted as a defect. Everything happens inside the region of interest of
the projected contours: the 4K frame is never touched as a whole.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import cv2
import numpy as np

from ..gcode.model import Loop
from .camera import CameraModel, Pose

SHIFT = 4                  # fillPoly fixed-point bits: contours keep 1/16 px precision
MARGIN_MIN_PX = 2     # the mask's erosion is never under this many pixels (see segment)
DEFAULT_MARGIN_MM = 0.25   # mask erosion: the wall seam is ~half a line width wide


@dataclass
class Segmentation:
    roi: tuple[int, int, int, int]     # x0, y0, x1, y1 in the full frame (px, end-exclusive)
    mask: np.ndarray | None            # uint8 0/255 over the ROI: the layer, eroded by the margin (None: not yet, see segment)
    layer_mask: np.ndarray             # uint8 0/255 over the ROI: XOR of the filled loops (not eroded)
    contours: list[np.ndarray] = field(default_factory=list)   # projected loops, full-frame px (float)
    objects: list[str | None] = field(default_factory=list)    # object label of each contour
    erode_px: int = 0
    px_per_mm: float = 0.0
    in_frame: bool = True              # every contour point is inside the frame
    open_sides: tuple = (False, False, False, False)   # erode_px's: the layer runs on past the frame there

    @property
    def empty(self) -> bool:
        return self.mask.size == 0 or not self.mask.any()

    @property
    def offset(self) -> np.ndarray:
        return np.array([self.roi[0], self.roi[1]], dtype=float)


def outer_loops(loops: Iterable[Loop], excluded: Iterable[str] = ()) -> list[Loop]:
    """The loops that take part: at least 3 points, object not excluded during the print, and
    (for loops derived from geometry, without slicer markers) no second perimeter hugging
    another loop from inside: XORed, the pair would leave only a thin band to judge."""
    ex = set(excluded or ())
    use = [lp for lp in loops if len(lp.points) >= 3 and (lp.object is None or lp.object not in ex)]
    if sum(lp.source == "geometry" for lp in use) < 2:
        return use
    return [lp for lp in use if not (lp.source == "geometry" and any(_hugs(lp, o) for o in use if o is not lp))]


def _hugs(inner: Loop, outer: Loop, gap_mm: float = 1.2) -> bool:
    """`inner` lies inside `outer`, everywhere within `gap_mm` of it (a parallel perimeter)."""
    a_in, a_out = abs(inner.area), abs(outer.area)
    if a_in >= a_out or a_in <= 0:
        return False
    c = np.asarray(outer.points, np.float32).reshape(-1, 1, 2)
    pts = np.asarray(inner.points, float)[:: max(1, len(inner.points) // 64)]
    d = np.array([cv2.pointPolygonTest(c, (float(x), float(y)), True) for x, y in pts])
    return bool(np.all(d >= -1e-6) and np.all(d <= gap_mm))


def project_loops(loops: Sequence[Loop], z: float, camera: CameraModel, pose: Pose) -> list[np.ndarray]:
    """Each loop's points on the plane Z = z, projected to full-frame pixels (one projectPoints call)."""
    if not loops:
        return []
    sizes = [len(lp.points) for lp in loops]
    px = camera.project_xy(np.concatenate([np.asarray(lp.points, float) for lp in loops]), z, pose)
    return np.split(px, np.cumsum(sizes)[:-1])


def roi_of(contours: Sequence[np.ndarray], image_size: tuple[int, int], pad: int) -> tuple[int, int, int, int]:
    w, h = image_size
    if not contours:
        return (0, 0, 0, 0)
    allp = np.concatenate(contours)
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    if len(allp) == 0:
        return (0, 0, 0, 0)
    x0 = int(max(0, np.floor(allp[:, 0].min()) - pad))
    y0 = int(max(0, np.floor(allp[:, 1].min()) - pad))
    x1 = int(min(w, np.ceil(allp[:, 0].max()) + pad + 1))
    y1 = int(min(h, np.ceil(allp[:, 1].max()) + pad + 1))
    if x1 <= x0 or y1 <= y0:
        return (0, 0, 0, 0)
    return (x0, y0, x1, y1)


def xor_fill(contours: Sequence[np.ndarray], roi: tuple[int, int, int, int]) -> np.ndarray:
    """Fill each contour and XOR it into a zero mask over the ROI (the paper's segmentation).

    Each fill touches only its own bounding box, so a small hole costs little; the largest is
    filled straight into the empty mask (XOR does not care about the order; a fill only ever
    sets pixels inside its box, so the same pixels)."""
    x0, y0, x1, y1 = roi
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    scale = float(1 << SHIFT)
    fills = []
    H, W = mask.shape
    for c in contours:
        if len(c) < 3 or not np.isfinite(c).all():
            continue
        local = c - (x0, y0)
        (lx, ly), (hx, hy) = local.min(axis=0).tolist(), local.max(axis=0).tolist()
        bx0, by0 = max(0, math.floor(lx)), max(0, math.floor(ly))
        bx1, by1 = min(W, math.ceil(hx) + 2), min(H, math.ceil(hy) + 2)
        if bx1 <= bx0 or by1 <= by0:
            continue
        fills.append(((bx1 - bx0) * (by1 - by0), len(fills), local, bx0, by0, bx1, by1))
    fills.sort(key=lambda f: (-f[0], f[1]))
    for k, (_, _, local, bx0, by0, bx1, by1) in enumerate(fills):
        if k == 0:
            pts = np.round(local * scale).astype(np.int32).reshape(-1, 1, 2)
            cv2.fillPoly(mask, [pts], 255, lineType=cv2.LINE_8, shift=SHIFT)
            continue
        tmp = np.zeros((by1 - by0, bx1 - bx0), np.uint8)
        pts = np.round((local - (bx0, by0)) * scale).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(tmp, [pts], 255, lineType=cv2.LINE_8, shift=SHIFT)
        sub = mask[by0:by1, bx0:bx1]
        cv2.bitwise_xor(sub, tmp, dst=sub)
    return mask


def erode_square(mask: np.ndarray, radius: int, open_sides: Sequence[bool] = (False, False, False, False)) -> np.ndarray:
    """erode_px with the (2 radius + 1) square around its octagon: a subset of erode_px's result
    (the octagon lies inside the square), at a fraction of its cost (separable)."""
    if radius <= 0 or mask.size == 0:
        return mask
    if any(open_sides):
        l, t, r, b = (radius if o else 0 for o in open_sides)
        big = cv2.copyMakeBorder(mask, t, b, l, r, cv2.BORDER_REPLICATE)
        return erode_square(big, radius)[t:t + mask.shape[0], l:l + mask.shape[1]]
    return cv2.erode(mask, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)


def mask_holds(seg: "Segmentation", n: int) -> bool:
    """Does the layer's eroded mask hold at least `n` pixels? A segmentation made with
    erode=False (seg.mask None) is eroded here only when the cheaper bound does not answer:
    erode_square's result lies inside erode_px's, so when it holds `n` pixels so does the mask."""
    if seg.mask is None:
        if n >= 1 and cv2.countNonZero(erode_square(seg.layer_mask, seg.erode_px, seg.open_sides)) >= n:
            return True
        seg.mask = erode_px(seg.layer_mask, seg.erode_px, seg.open_sides)
    return not seg.empty and int(cv2.countNonZero(seg.mask)) >= n


def erode_px(mask: np.ndarray, radius: int, open_sides: Sequence[bool] = (False, False, False, False)) -> np.ndarray:
    """Shrink the mask by `radius` px with an octagon (a square then a diamond: within 4 % of
    a disc, and a fraction of the cost of a disc kernel or a distance transform). `open_sides`
    (left, top, right, bottom): sides where the layer continues past the mask's border; the
    border is not an edge there and is not eroded from."""
    if radius <= 0 or mask.size == 0:
        return mask.copy()
    if any(open_sides):
        l, t, r, b = (radius if o else 0 for o in open_sides)
        big = cv2.copyMakeBorder(mask, t, b, l, r, cv2.BORDER_REPLICATE)
        return np.ascontiguousarray(erode_px(big, radius)[t:t + mask.shape[0], l:l + mask.shape[1]])
    a = int(round(0.414 * radius))
    out = cv2.erode(mask, np.ones((2 * a + 1, 2 * a + 1), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0) if a else mask
    b = radius - a
    if b > 0:
        out = cv2.erode(out, cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)), iterations=b,
                        borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return out


def coverage_mask(strokes, z: float, camera: CameraModel, pose: Pose, roi: tuple[int, int, int, int],
                  px_per_mm: float, height: float = 0.2, filament_diameter: float = 1.75,
                  nozzle_mm: float = 0.4, flow_mm: float = 0.15, warp: np.ndarray | None = None) -> np.ndarray:
    """Where the layer's own extrusion lines lie (each drawn at its width from E), over the ROI.
    Gaps the slicer leaves open by design (sparse infill) are outside it."""
    from .render import Strokes  # the renderer's move arrays and width model

    x0, y0, x1, y1 = roi
    out = np.zeros((y1 - y0, x1 - x0), np.uint8)
    st = Strokes.of(strokes).extruding()
    if len(st) == 0 or out.size == 0:
        return out
    n = len(st)
    px = camera.project_xy(np.concatenate([np.column_stack([st.x0, st.y0]), np.column_stack([st.x1, st.y1])]), z, pose)
    if warp is not None:
        px = px @ warp[:, :2].T + warp[:, 2]
    seg = np.stack([px[:n], px[n:]], axis=1) - (x0, y0)
    ok = np.all(np.isfinite(seg.reshape(n, 4)), axis=1)
    pts = np.round(seg * 8).astype(np.int32)
    q = np.clip(np.round(st.widths(height, filament_diameter, nozzle_mm) * px_per_mm), 1, 255).astype(np.int32)
    for thick in np.unique(q[ok]):
        sel = ok & (q == thick)
        cv2.polylines(out, list(pts[sel]), False, 255, int(thick), cv2.LINE_8, shift=3)
    r = int(round(flow_mm * px_per_mm / 2))
    if r > 0:
        out = cv2.morphologyEx(out, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    return out


def segment(loops: Sequence[Loop], z: float, camera: CameraModel, pose: Pose, *,
            margin_mm: float = DEFAULT_MARGIN_MM, excluded: Iterable[str] = (),
            pad_px: int = 6, px_per_mm: float | None = None, coverage=None,
            layer_height: float = 0.2, filament_diameter: float = 1.75, nozzle_mm: float = 0.4,
            warp: np.ndarray | None = None, projected: Segmentation | None = None, erode: bool = True) -> Segmentation:
    """The layer's mask in the frame taken at `pose` (nozzle X, Y, Z), cropped to the contours' ROI.

    `coverage` (optional, beyond the paper): the layer's extrusion moves (gcode.moves.layer_moves,
    excluded objects' moves removed); the mask is then also limited to where lines were laid,
    so a layer with sparse infill is judged on its extrusion only.

    `warp` (optional): a 2x3 pixel-space similarity applied to the projected outline (and
    lines): the outline registration's correction (vision/register.py).

    `projected` (optional): an unwarped segmentation of the same loops, z, camera, pose and
    `excluded`, whose projection and scale are used instead of projecting again.

    `erode=False`: the margin's erosion is left out (`mask` None; `mask_holds` erodes when it
    must): detect() registers with the first segmentation's outline and then segments again."""
    use = outer_loops(loops, excluded)
    contours = project_loops(use, z, camera, pose) if projected is None else projected.contours
    if warp is not None:
        contours = [c @ warp[:, :2].T + warp[:, 2] for c in contours]
    roi = roi_of(contours, camera.image_size, pad_px)
    if px_per_mm is None:
        px_per_mm = ppm_at_layer(use, z, camera, pose) if projected is None else projected.px_per_mm
        if warp is not None:
            px_per_mm *= float(np.sqrt(abs(np.linalg.det(warp[:, :2]))))
    erode_n = int(round(max(0.0, margin_mm) * px_per_mm))
    if margin_mm > 0:
        # never under MARGIN_MIN_PX: a wall's edge spreads over ~2 px in any photo (optics,
        # demosaicing, JPEG) and registration leaves ~1 px, whatever the scale
        erode_n = max(erode_n, MARGIN_MIN_PX)
    if roi[2] <= roi[0]:
        empty = np.zeros((0, 0), np.uint8)
        return Segmentation(roi, empty, empty, contours, [lp.object for lp in use], erode_n, px_per_mm, False)
    layer = xor_fill(contours, roi)
    if coverage is not None:
        cv2.bitwise_and(layer, coverage_mask(coverage, z, camera, pose, roi, px_per_mm, layer_height,
                                             filament_diameter, nozzle_mm, warp=warp), dst=layer)
    w, h = camera.image_size
    in_frame = bool(all(np.all((c[:, 0] >= 0) & (c[:, 0] < w) & (c[:, 1] >= 0) & (c[:, 1] < h)) for c in contours))
    sides = _open_sides(contours, roi, (w, h))
    return Segmentation(roi, erode_px(layer, erode_n, sides) if erode else None, layer, contours,
                        [lp.object for lp in use], erode_n, px_per_mm, in_frame, sides)


def _open_sides(contours: Sequence[np.ndarray], roi: tuple[int, int, int, int], size: tuple[int, int]) -> tuple:
    """The sides (left, top, right, bottom) where the layer runs on past the frame: the frame's
    edge is no wall there, so the margin is not taken from it (a hole cut by the frame's edge is
    still a hole)."""
    w, h = size
    allp = np.concatenate([c for c in contours if len(c)]) if contours else np.zeros((0, 2))
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    if len(allp) == 0:
        return (False, False, False, False)
    x0, y0, x1, y1 = roi
    return (x0 == 0 and allp[:, 0].min() <= 0.5, y0 == 0 and allp[:, 1].min() <= 0.5,
            x1 == w and allp[:, 0].max() >= w - 0.5, y1 == h and allp[:, 1].max() >= h - 0.5)


def ppm_at_layer(loops: Sequence[Loop], z: float, camera: CameraModel, pose: Pose) -> float:
    if not loops:
        return camera.px_per_mm(pose, z)
    allp = np.concatenate([np.asarray(lp.points, float) for lp in loops])
    centre = (allp.min(axis=0) + allp.max(axis=0)) / 2
    return camera.px_per_mm(pose, z, at_xy=centre)
