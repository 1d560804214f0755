"""Render what the head camera sees after a layer (the simulator's camera and the tests').

The layer is drawn in a bed-millimetre raster at about the camera's px/mm:
every extrusion move becomes a ridge of its true width (from E, the layer
height and the filament diameter, the slicer's rounded-rectangle section),
shaded brighter on top and darker at its flanks; the layer below shows where
the newest one leaves it uncovered, a little darker (with `grooves=True`: in the
grooves between the newest lines darker still by the sky they hide, `_sky_view`,
and the melt creep closing only short joints); beyond that
the dark bed or chamber floor. Defects (holes, and gaps along a line) remove the newest
layer's extrusion and read dark. The raster is warped into the frame with the
same camera model the detector uses (pixel -> bed on the layer plane, so tilt
and lens distortion come out right), then light gradient, vignetting, camera
blur and noise are applied. Only the layer's region of the frame is rendered
in detail; the rest of the 4K frame is the dark, evenly lit bed.

Deterministic from the seed. Known simplifications: the layer below is drawn
without its 0.2 mm parallax (~2 px at the frame edge), no specular glints off
the bed, no perspective foreshortening of ridge heights.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import cv2
import numpy as np

from ..gcode.model import Loop
from .camera import CameraModel, Pose


# ---- inputs ---------------------------------------------------------------
@dataclass
class Strokes:
    """Extrusion moves of one layer: segment ends (mm) and filament length per move (mm)."""

    x0: np.ndarray
    y0: np.ndarray
    x1: np.ndarray
    y1: np.ndarray
    e: np.ndarray
    width: np.ndarray | None = None      # line width (mm) when known (e.g. ;WIDTH: comments)

    @classmethod
    def of(cls, moves: Any) -> "Strokes":
        """From a Strokes, gcode.moves' per-move arrays (attributes or keys x0 y0 x1 y1 e), or an (N, 5) array."""
        if isinstance(moves, Strokes):
            return moves
        if isinstance(moves, np.ndarray):
            a = np.asarray(moves, float).reshape(-1, 5)
            return cls(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4])
        get = (lambda k: moves.get(k)) if isinstance(moves, dict) else (lambda k: getattr(moves, k, None))
        arr = {k: get(k) for k in ("x0", "y0", "x1", "y1", "e")}
        if any(v is None for v in arr.values()):
            raise TypeError("moves need x0, y0, x1, y1, e arrays")
        w = get("width")
        return cls(*(np.asarray(arr[k], float) for k in ("x0", "y0", "x1", "y1", "e")),
                   width=None if w is None else np.asarray(w, float))

    def extruding(self) -> "Strokes":
        L = np.hypot(self.x1 - self.x0, self.y1 - self.y0)
        k = (self.e > 0) & (L > 1e-4) & np.isfinite(self.x0) & np.isfinite(self.x1)
        return Strokes(self.x0[k], self.y0[k], self.x1[k], self.y1[k], self.e[k],
                       None if self.width is None else self.width[k])

    def __len__(self) -> int:
        return len(self.x0)

    def bbox(self) -> tuple[float, float, float, float] | None:
        if len(self) == 0:
            return None
        xs = np.concatenate([self.x0, self.x1])
        ys = np.concatenate([self.y0, self.y1])
        return float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max())

    def widths(self, height: float, filament_diameter: float, nozzle: float) -> np.ndarray:
        """Line width from the extruded volume: section A = (w - h) h + pi h^2 / 4 (Slic3r's model)."""
        if self.width is not None and np.all(np.isfinite(self.width)) and np.all(self.width > 0):
            return self.width
        L = np.hypot(self.x1 - self.x0, self.y1 - self.y0)
        area = self.e * math.pi * (filament_diameter / 2) ** 2 / np.maximum(L, 1e-6)
        w = area / height + height * (1 - math.pi / 4)
        return np.clip(w, 0.3 * nozzle, 3.0 * nozzle)


@dataclass(frozen=True)
class Filament:
    name: str
    bgr: tuple[float, float, float]    # albedo 0..1
    contrast: float = 0.35             # ridge shading depth (top vs flank)
    shadow: float = 0.32               # how bright a hole's floor is, relative to the layer below
    specular: float = 0.06             # highlight on ridge tops (absolute, 0..1)
    translucency: float = 0.0          # 0 opaque .. 1 clear: light bleeds, shading softens


COLOURS: dict[str, Filament] = {
    "white": Filament("white", (0.90, 0.90, 0.88)),
    "grey": Filament("grey", (0.50, 0.50, 0.50)),
    "black": Filament("black", (0.075, 0.075, 0.08), contrast=0.4, shadow=0.35, specular=0.06),
    "red": Filament("red", (0.16, 0.14, 0.80)),
    "blue": Filament("blue", (0.78, 0.35, 0.12)),
    "green": Filament("green", (0.25, 0.66, 0.22)),
    "yellow": Filament("yellow", (0.15, 0.82, 0.90)),
    "orange": Filament("orange", (0.10, 0.45, 0.95)),
    "natural": Filament("natural", (0.78, 0.80, 0.76), contrast=0.14, shadow=0.58, specular=0.04, translucency=0.6),
}
BED_BGR = (0.075, 0.07, 0.065)          # dark PEI / enclosure floor, 0..1


def filament(colour: str | Filament) -> Filament:
    """A named filament (COLOURS) or an opaque one from '#rrggbb'."""
    if isinstance(colour, Filament):
        return colour
    c = colour.strip().lower()
    if c in COLOURS:
        return COLOURS[c]
    if c in ("clear", "translucent", "transparent"):
        return COLOURS["natural"]
    if c.startswith("#") and len(c) == 7:
        try:
            r, g, b = (int(c[i:i + 2], 16) / 255.0 for i in (1, 3, 5))
        except ValueError:
            pass
        else:
            return Filament(c, (b, g, r))
    raise ValueError(f"unknown colour {colour!r}: use one of {', '.join(COLOURS)} or #rrggbb")


@dataclass
class Light:
    gain: float = 1.0                  # exposure x light level
    gradient: float = 0.2              # brightness change across the frame (fraction, +- half each side)
    gradient_deg: float = 30.0         # direction of the gradient in the image
    vignetting: float = 0.25           # brightness loss at the frame corners (fraction)
    noise: float = 2.0                 # sensor noise, gray levels (std)
    blur_px: float = 1.2               # camera blur (Gaussian sigma, px)
    glints: float = 0.0                # specular glints per mm^2 of layer (saturated specks on ridge tops and hole floors)
    streaks: float = 0.0               # specular streaks along the lines (0..1: strength of a side light's sheen)

    @classmethod
    def random(cls, rng: np.random.Generator) -> "Light":
        return cls(gain=float(rng.uniform(0.5, 1.1)), gradient=float(rng.uniform(0.0, 0.6)),
                   gradient_deg=float(rng.uniform(0, 360)), vignetting=float(rng.uniform(0.0, 0.45)),
                   noise=float(rng.uniform(0.8, 4.0)), blur_px=float(rng.uniform(0.6, 2.0)))

    @classmethod
    def real(cls, rng: np.random.Generator) -> "Light":
        """Light like the real photos': glints, side-light streaks, strong vignetting and
        gradients. Held out: the detector's settings were not tuned on these frames."""
        return cls(gain=float(rng.uniform(0.6, 1.1)), gradient=float(rng.uniform(0.3, 0.8)),
                   gradient_deg=float(rng.uniform(0, 360)), vignetting=float(rng.uniform(0.3, 0.6)),
                   noise=float(rng.uniform(1.5, 5.0)), blur_px=float(rng.uniform(0.8, 2.2)),
                   glints=float(rng.uniform(0.2, 1.5)), streaks=float(rng.uniform(0.2, 0.8)))


@dataclass
class DefectSpec:
    x_mm: float
    y_mm: float
    size_mm: float                     # hole diameter, or gap length
    kind: str = "hole"                 # hole | gap (line missing there) | thin (line thinned to a thread)
                                       # | seam (two neighbouring lines apart: a thin gap along the toolpath)
    angle_deg: float | None = None     # gap direction; None = along the nearest line
    width_mm: float | None = None      # seam: the gap's width (default 0.15 mm)


# ---- synthetic parts (tests, and a fallback when no G-code is at hand) -----
def rect_loop(x0: float, y0: float, x1: float, y1: float, obj: str | None = None) -> Loop:
    return Loop(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float), obj)


def synthetic_layer(shapes: Sequence[tuple], *, line_width: float = 0.45, height: float = 0.2,
                    perimeters: int = 2, infill_deg: float = 45.0, filament_diameter: float = 1.75
                    ) -> tuple[list[Loop], Strokes]:
    """A layer made of axis-aligned rectangles: each shape is (outer_rect, [hole_rects], object_name).
    Returns the external-perimeter loops (outer and hole walls) and all extrusion strokes
    (perimeters plus a raster infill at `infill_deg`), E from the line width."""
    loops: list[Loop] = []
    segs: list[tuple[float, float, float, float]] = []
    for outer, holes, obj in shapes:
        for k in range(perimeters):
            o = line_width * (k + 0.5)
            r = (outer[0] + o, outer[1] + o, outer[2] - o, outer[3] - o)
            segs += _rect_segments(r)
            if k == 0:
                loops.append(rect_loop(*r, obj))
            for h in holes:
                hr = (h[0] - o, h[1] - o, h[2] + o, h[3] + o)
                segs += _rect_segments(hr)
                if k == 0:
                    loops.append(rect_loop(*hr, obj))
        o = line_width * (perimeters - 0.3)   # infill overlaps the inner perimeter, as slicers do
        region = [(outer[0] + o, outer[1] + o, outer[2] - o, outer[3] - o)] + [(h[0] - o, h[1] - o, h[2] + o, h[3] + o) for h in holes]
        segs += raster_fill([rect_loop(*r).points for r in region], line_width, infill_deg)
    a = np.array(segs, float).reshape(-1, 4)
    L = np.hypot(a[:, 2] - a[:, 0], a[:, 3] - a[:, 1])
    area = (line_width - height) * height + math.pi * height * height / 4
    e = L * area / (math.pi * (filament_diameter / 2) ** 2)
    return loops, Strokes(a[:, 0], a[:, 1], a[:, 2], a[:, 3], e)


def _rect_segments(r) -> list[tuple[float, float, float, float]]:
    x0, y0, x1, y1 = r
    return [(x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)]


def raster_fill(polys: Sequence[np.ndarray], spacing: float, angle_deg: float) -> list[tuple[float, float, float, float]]:
    """Parallel lines `spacing` apart filling the even-odd region of `polys`, at `angle_deg`."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    rot = np.array([[c, s], [-s, c]])          # into the frame where the lines run along x
    rp = [np.asarray(p, float) @ rot.T for p in polys]
    ys = np.concatenate([p[:, 1] for p in rp])
    out = []
    for y in np.arange(ys.min() + spacing / 2, ys.max(), spacing):
        xs = []
        for p in rp:
            q = np.roll(p, -1, axis=0)
            cross = ((p[:, 1] <= y) & (q[:, 1] > y)) | ((q[:, 1] <= y) & (p[:, 1] > y))
            t = (y - p[cross, 1]) / (q[cross, 1] - p[cross, 1])
            xs.extend(p[cross, 0] + t * (q[cross, 0] - p[cross, 0]))
        xs.sort()
        for x0, x1 in zip(xs[0::2], xs[1::2]):
            if x1 - x0 > 1e-3:
                p0 = np.array([x0, y]) @ rot
                p1 = np.array([x1, y]) @ rot
                out.append((p0[0], p0[1], p1[0], p1[1]))
    return out


# ---- rendering ------------------------------------------------------------
@dataclass
class _Raster:
    x0: float
    y0: float
    s: float          # raster px per mm
    w: int
    h: int

    def to_px(self, x, y):
        return (np.asarray(x) - self.x0) * self.s, (np.asarray(y) - self.y0) * self.s


def render_layer(camera: CameraModel, pose: Pose, z: float, strokes: Any, *, height: float = 0.2,
                 below: Any = None, filament_diameter: float = 1.75, nozzle_mm: float = 0.4,
                 defects: int | Sequence[DefectSpec] = 0, defect_size: tuple[float, float] = (0.4, 8.0),
                 colour: str | Filament = "white", light: Light | None = None, seed: int = 0,
                 keep_out_mm: float = 0.55, full_frame: bool = True, flow_mm: float = 0.15,
                 distortion: Sequence[float] | None = None, grooves: bool = False) -> tuple[np.ndarray, dict]:
    """The frame the head camera takes with the nozzle at `pose` after the layer `strokes` at `z`.

    `below`: the previous layer's strokes (default: the same strokes). `defects`: how many random
    ones (sizes log-uniform in `defect_size`, kept `keep_out_mm` inside the layer so the
    detector's wall margin does not hide them), or explicit DefectSpecs. `grooves`: the layer
    below shaded by the sky it sees between the newest lines, and thin gaps left open where they
    run along the lines (under-extrusion); off by default, so every figure measured on the
    renderer so far stays comparable. Returns (BGR uint8 image,
    truth) where truth["defects"] lists x_mm, y_mm, size_mm, kind, centroid_px of the injected
    defects and truth["voids"] the toolpath's own small uncovered spots (slicer-made holes, e.g.
    where perimeters meet at a sharp corner): real, and seen by a detector, but not injected."""
    rng = np.random.default_rng(seed)
    fil = filament(colour)
    light = light or Light()
    if distortion is not None:
        camera = CameraModel(camera.image_size, camera.camera_matrix, np.asarray(distortion, float),
                             camera.T_camera_nozzle, dict(camera.extra))
    cur = Strokes.of(strokes).extruding()
    low = Strokes.of(below).extruding() if below is not None else cur
    if len(cur) == 0:
        raise ValueError("the layer has no extrusion moves to render")
    bb = cur.bbox()
    ppm = camera.px_per_mm(pose, z, at_xy=((bb[0] + bb[2]) / 2, (bb[1] + bb[3]) / 2))
    ras = _raster_for(bb, ppm, camera, pose, z)
    wmap_c, ridge_c = _ridges(cur, ras, height, filament_diameter, nozzle_mm)
    wmap_b, ridge_b = _ridges(low, ras, height, filament_diameter, nozzle_mm)
    # Molten plastic creeps into hair-thin gaps between neighbouring lines.
    cov_c = _flow(wmap_c > 0, ras, flow_mm, 2 * nozzle_mm if grooves else None)
    # Squished plastic has no sharp grooves: where neighbouring lines touch, or molten plastic
    # filled a hair-thin gap, the surface dips but does not fall to the bottom of a line's flank.
    ridge_c = np.maximum(ridge_c, np.float32(0.3) * cov_c.astype(np.float32))
    ridge_c = np.maximum(ridge_c, np.float32(0.6) * (cov_c & (wmap_c == 0)).astype(np.float32))
    voids = _voids(cov_c, ras, camera, pose, z, nozzle_mm)
    specs = list(defects) if not isinstance(defects, int) else _random_defects(
        int(defects), defect_size, cur, cov_c, ras, camera, pose, z, keep_out_mm, height, filament_diameter, nozzle_mm, rng)
    hole = _defect_mask(specs, cur, ras, height, filament_diameter, nozzle_mm)
    sky = _sky_view(wmap_c, cov_c, wmap_b > 0, ras, height) if grooves else None
    tex = _shade(fil, ridge_c, ridge_b, cov_c, wmap_b > 0, hole, ras, rng, sky)
    if light.glints > 0 or light.streaks > 0:
        _speculars(tex, ridge_c, cov_c, hole, ras, light, fil, rng)
    img, roi = _to_frame(tex, ras, camera, pose, z, light, fil, rng, full_frame)
    truth = {
        "defects": [_truth_row(d, camera, pose, z) for d in specs],
        "voids": voids,
        "pose": [float(v) for v in pose], "z": float(z), "colour": fil.name, "seed": int(seed),
        "light": asdict(light), "roi": list(roi), "px_per_mm": round(float(ppm), 3),
    }
    return img, truth


def _flow(cov: np.ndarray, ras: "_Raster", flow_mm: float, reach_mm: float | None = None) -> np.ndarray:
    """The melt creep: gaps thinner than `flow_mm` close, but only in pieces no longer than
    `reach_mm` (two nozzle widths). The creep is surface tension smoothing a joint where two
    lines' melt meets (a corner, a turn, where infill meets a perimeter), fed by the melt within
    about a line width of it; at the slicer's E every such piece is under 0.4 mm long (bellows
    layers). A thin groove that runs along the lines for millimetres is the lines being too
    narrow (under-extrusion: 98 % of the creep's area at half the E is in pieces over 1 mm),
    and closing it would take melt that was never extruded: it stays open."""
    r = int(round(flow_mm * ras.s / 2))
    if r < 1:
        return cov
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    closed = cv2.morphologyEx(cov.astype(np.uint8), cv2.MORPH_CLOSE, k)
    if reach_mm is None:                                   # every thin gap closes (the default renderer)
        return closed > 0
    add = cv2.subtract(closed, cov.astype(np.uint8))
    n, lab, st, _ = cv2.connectedComponentsWithStats(add, connectivity=8)
    if n <= 1:
        return closed > 0
    keep = np.maximum(st[:, 2], st[:, 3]) <= reach_mm * ras.s
    keep[0] = False
    return cov | keep[lab]


def _voids(cov: np.ndarray, ras: "_Raster", camera: CameraModel, pose: Pose, z: float, nozzle: float) -> list[dict]:
    """The toolpath's own small uncovered spots (0.25 to 3 nozzle widths across): what stays
    uncovered once the large open areas (outside, chambers, sparse infill) are set aside."""
    free = (~cov).astype(np.uint8)
    r = max(2, int(round(1.5 * nozzle * ras.s / 2)))
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    big = cv2.dilate(cv2.morphologyEx(free, cv2.MORPH_OPEN, disc), np.ones((5, 5), np.uint8))
    small = cv2.bitwise_and(free, cv2.bitwise_not(big) & 1)
    n, lab, st, cen = cv2.connectedComponentsWithStats(small, connectivity=8)
    out = []
    a_lo, a_hi = math.pi / 4 * (0.25 * nozzle) ** 2 * ras.s ** 2, math.pi / 4 * (3 * nozzle) ** 2 * ras.s ** 2
    for i in range(1, n):
        x, y, w, h, a = st[i]
        if not a_lo <= a <= a_hi:
            continue
        bx, by = ras.x0 + cen[i, 0] / ras.s, ras.y0 + cen[i, 1] / ras.s
        px = camera.project_xy(np.array([[bx, by]]), z, pose)[0]
        out.append({"x_mm": round(float(bx), 4), "y_mm": round(float(by), 4),
                    "size_mm": round(float(math.sqrt(4 * a / math.pi) / ras.s), 4), "kind": "void",
                    "centroid_px": [round(float(px[0]), 2), round(float(px[1]), 2)]})
    return out


def _truth_row(d: DefectSpec, camera: CameraModel, pose: Pose, z: float) -> dict:
    c = camera.project_xy(np.array([[d.x_mm, d.y_mm]]), z, pose)[0]
    row = {"x_mm": round(d.x_mm, 4), "y_mm": round(d.y_mm, 4), "size_mm": round(d.size_mm, 4), "kind": d.kind,
           "centroid_px": [round(float(c[0]), 2), round(float(c[1]), 2)]}
    if d.kind == "seam":
        row["width_mm"] = round(d.width_mm if d.width_mm is not None else 0.15, 4)
    return row


def _raster_for(bb, ppm: float, camera: CameraModel, pose: Pose, z: float) -> _Raster:
    pad = 2.5
    x0, y0, x1, y1 = bb[0] - pad, bb[1] - pad, bb[2] + pad, bb[3] + pad
    fp = camera.footprint(pose, z)
    if np.all(np.isfinite(fp)):            # only what the frame can show
        x0, y0 = max(x0, fp[:, 0].min() - 1), max(y0, fp[:, 1].min() - 1)
        x1, y1 = min(x1, fp[:, 0].max() + 1), min(y1, fp[:, 1].max() + 1)
    s = float(np.clip(ppm, 8.0, 60.0))
    w, h = max(2, int(math.ceil((x1 - x0) * s))), max(2, int(math.ceil((y1 - y0) * s)))
    if w * h > 40e6:
        raise ValueError("the layer is far larger than the frame: render it tile by tile (vision.pose)")
    return _Raster(x0, y0, s, w, h)


def _ridges(st: Strokes, ras: _Raster, height: float, fd: float, nozzle: float) -> tuple[np.ndarray, np.ndarray]:
    """Width map (uint8, 0.01 mm units, 0 = no extrusion) and ridge profile (float32 0..1)."""
    wmap = np.zeros((ras.h, ras.w), np.uint8)
    centre = np.full((ras.h, ras.w), 255, np.uint8)
    if len(st) == 0:
        return wmap, np.zeros((ras.h, ras.w), np.float32)
    w_mm = st.widths(height, fd, nozzle)
    ax, ay = ras.to_px(st.x0, st.y0)
    bx, by = ras.to_px(st.x1, st.y1)
    sh = 8.0  # 3-bit sub-pixel
    pts = np.round(np.stack([np.column_stack([ax, ay]), np.column_stack([bx, by])], axis=1) * sh).astype(np.int32)
    q = np.clip(np.round(w_mm * 100), 1, 255).astype(np.int32)
    for val in np.unique(q):
        sel = q == val
        thick = max(1, int(round(val / 100.0 * ras.s)))
        cv2.polylines(wmap, list(pts[sel]), False, int(val), thick, cv2.LINE_8, shift=3)
    cv2.polylines(centre, list(pts), False, 0, 1, cv2.LINE_8, shift=3)
    d = cv2.distanceTransform(centre, cv2.DIST_L2, 3)
    half = wmap.astype(np.float32) * (ras.s / 200.0)
    u = np.where(half > 0, d / np.maximum(half, 1e-3), 1.0)
    ridge = np.sqrt(np.clip(1.0 - u * u, 0.0, 1.0)).astype(np.float32)
    return wmap, ridge


def _random_defects(n, size, cur: Strokes, cov: np.ndarray, ras: _Raster, camera, pose, z, keep_out, height,
                    fd, nozzle, rng) -> list[DefectSpec]:
    if n <= 0:
        return []
    solid = cv2.morphologyEx(cov.astype(np.uint8) * 255, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    # Only where the camera sees it, away from the frame edge.
    dist = cv2.distanceTransform(solid, cv2.DIST_L2, 5) / ras.s     # mm to the nearest uncovered point
    lo, hi = size
    out: list[DefectSpec] = []
    for _ in range(n):
        for _attempt in range(30):
            d = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
            free = dist.copy()
            for o in out:
                cx, cy = ras.to_px(o.x_mm, o.y_mm)
                cv2.circle(free, (int(cx), int(cy)), int((o.size_mm / 2 + d / 2 + 1.5) * ras.s), 0.0, -1)
            ys, xs = np.nonzero(free >= d / 2 + keep_out)
            if len(xs) == 0:
                continue
            k = int(rng.integers(len(xs)))
            x = ras.x0 + (xs[k] + 0.5) / ras.s
            y = ras.y0 + (ys[k] + 0.5) / ras.s
            if not camera.sees(np.array([[x, y, z]]), pose, margin_px=(d / 2 + 1) * ras.s):
                continue
            u = rng.random()
            kind = "hole" if d < 1.2 or u < 0.5 else ("gap" if u < 0.8 else "thin")
            out.append(DefectSpec(x, y, d, kind))
            break
    return out


def _defect_mask(specs: Sequence[DefectSpec], cur: Strokes, ras: _Raster, height, fd, nozzle) -> np.ndarray:
    """Float mask 0..1 of missing extrusion (soft-edged)."""
    m = np.zeros((ras.h, ras.w), np.uint8)
    if not specs:
        return m.astype(np.float32)
    w_all = cur.widths(height, fd, nozzle)
    for d in specs:
        cx, cy = ras.to_px(d.x_mm, d.y_mm)
        if d.kind == "pore":       # a real-looking pore: an ellipse along the line, 1.5-3.5 x longer than wide
            ang, _ = _nearest_line(cur, w_all, d.x_mm, d.y_mm) if d.angle_deg is None else (math.radians(d.angle_deg), 0.0)
            aspect = 1.5 + 2.0 * ((hash((round(d.x_mm, 3), round(d.y_mm, 3))) % 1000) / 1000.0)
            ax = (d.size_mm / 2 * ras.s, d.size_mm / 2 / aspect * ras.s)
            cv2.ellipse(m, (int(round(cx * 8)), int(round(cy * 8))), (int(round(ax[0] * 8)), int(round(ax[1] * 8))),
                        math.degrees(ang), 0, 360, 255, -1, cv2.LINE_AA, shift=3)
            continue
        if d.kind == "seam":       # a thin gap between two lines, along them, at the line's edge
            ang, w = _nearest_line(cur, w_all, d.x_mm, d.y_mm) if d.angle_deg is None else (math.radians(d.angle_deg), float(np.median(w_all)))
            gw = d.width_mm if d.width_mm is not None else 0.15
            half = d.size_mm / 2
            dx, dy = math.cos(ang) * half * ras.s, math.sin(ang) * half * ras.s
            p0 = (int(round((cx - dx) * 8)), int(round((cy - dy) * 8)))
            p1 = (int(round((cx + dx) * 8)), int(round((cy + dy) * 8)))
            cv2.line(m, p0, p1, 255, max(1, int(round(gw * ras.s))), cv2.LINE_AA, shift=3)
        elif d.kind in ("gap", "thin"):
            ang, w = _nearest_line(cur, w_all, d.x_mm, d.y_mm) if d.angle_deg is None else (math.radians(d.angle_deg), float(np.median(w_all)))
            w = max(w, 0.35)
            half = max(0.0, (d.size_mm - w) / 2)
            dx, dy = math.cos(ang) * half * ras.s, math.sin(ang) * half * ras.s
            p0 = (int(round((cx - dx) * 8)), int(round((cy - dy) * 8)))
            p1 = (int(round((cx + dx) * 8)), int(round((cy + dy) * 8)))
            cv2.line(m, p0, p1, 255, max(1, int(round(w * ras.s))), cv2.LINE_AA, shift=3)
            if d.kind == "thin":   # under-extruded: a thread of a quarter of the width is left
                cv2.line(m, p0, p1, 0, max(1, int(round(0.25 * w * ras.s))), cv2.LINE_AA, shift=3)
        else:
            cv2.circle(m, (int(round(cx * 8)), int(round(cy * 8))), int(round(d.size_mm / 2 * ras.s * 8)), 255, -1, cv2.LINE_AA, shift=3)
    return m.astype(np.float32) / 255.0


def _nearest_line(st: Strokes, widths: np.ndarray, x: float, y: float) -> tuple[float, float]:
    ax, ay, bx, by = st.x0, st.y0, st.x1, st.y1
    vx, vy = bx - ax, by - ay
    t = np.clip(((x - ax) * vx + (y - ay) * vy) / np.maximum(vx * vx + vy * vy, 1e-12), 0, 1)
    dd = np.hypot(ax + t * vx - x, ay + t * vy - y)
    i = int(np.argmin(dd))
    return math.atan2(vy[i], vx[i]), float(widths[i])


def _speculars(tex: np.ndarray, ridge: np.ndarray, cov: np.ndarray, hole: np.ndarray, ras: _Raster, light: Light,
               fil: Filament, rng) -> None:
    """Side-light streaks along the ridge tops and saturated glints (on tops, and on the wet
    floor of holes), in place. The glints are what a glossy print shows a head camera."""
    if light.streaks > 0:
        gy = cv2.Sobel(ridge, cv2.CV_32F, 0, 1, ksize=3)
        sheen = np.clip(-gy * ras.s * 0.02, 0, 1) ** 2 * light.streaks * (cov.astype(np.float32) * (1 - hole))
        tex += sheen[:, :, None] * 0.8
    if light.glints > 0:
        area_mm2 = float(cov.sum()) / (ras.s * ras.s)
        n = int(rng.poisson(light.glints * area_mm2))
        if n:
            top = np.argwhere((ridge > 0.85) & cov | (hole > 0.5))
            if len(top):
                pick = top[rng.integers(0, len(top), size=n)]
                spots = np.zeros(ridge.shape, np.float32)
                spots[pick[:, 0], pick[:, 1]] = rng.uniform(0.8, 3.0, size=n).astype(np.float32)
                sig = max(0.6, 0.03 * ras.s)
                spots = cv2.GaussianBlur(spots, (0, 0), sig) * (2 * math.pi * sig * sig)
                tex += np.minimum(spots, 3.0)[:, :, None]


# Horizon directions and radii (in units of the layer height) for the sky-view factor.
_SKY_DIRS = 16
_SKY_RADII = (0.15, 0.3, 0.5, 0.75, 1.0, 1.4, 2.0, 2.8, 4.0, 5.5)


def _sky_view(wmap_c: np.ndarray, cov_c: np.ndarray, cov_b: np.ndarray, ras: _Raster, height: float) -> np.ndarray | None:
    """Fraction of the diffuse light that reaches the layer below where it shows between the
    newest layer's lines (1 = open sky), or None where nothing of it shows.

    Physics: under diffuse light (ring light, chamber light) a Lambertian floor's irradiance is
    its cosine-weighted view factor of the sky. In each azimuth the lines beside it hide the sky
    below their horizon elevation a, and the cosine-weighted share above a is cos^2 a; the
    view factor is the mean over azimuths (horizon-based ambient occlusion). The occluders are
    the newest layer's lines as a height field over the floor: the slicer's section (a
    rectangle with half-round flanks of radius h/2), so a line's edge seen from above is its
    widest point, h/2 high, and its top, h high, lies h/2 further in. A long groove of width g
    between two such lines sees on average 0.35 of the sky at g = h/2, 0.53 at g = h, 0.22 at
    g = h/4 (this quadrature; crossed strings bound it: (sqrt(g^2 + d^2) - d) / g for vertical
    walls d = h/2 and d = h high at the edge give 0.41-0.24, 0.62-0.41, 0.24-0.12): so the
    narrower the lines, the wider and brighter their grooves, but every groove stays darker
    than an open floor. Where molten
    plastic closed a hair-thin gap (`_flow`) the line stands ~3/4 h high. Beyond 5.5 h a line
    hides under 3 % of the sky and is not looked for."""
    floor = cov_b & ~cov_c
    if not floor.any():
        return None
    s = ras.s
    hp = height * s                                        # layer height in raster px
    # Depth into the line from its edge, from the distance to the uncovered floor.
    e = cv2.distanceTransform((wmap_c > 0).astype(np.uint8), cv2.DIST_L2, 3)
    r0 = hp / 2
    flank = r0 + np.sqrt(np.clip(r0 * r0 - (r0 - np.minimum(e, r0)) ** 2, 0, None))
    H = np.where(wmap_c > 0, flank, np.where(cov_c, 0.75 * hp, 0.0)).astype(np.float32)
    ys, xs = np.nonzero(floor)
    hh, ww = H.shape
    acc = np.zeros(len(ys), np.float32)
    for k in range(_SKY_DIRS):
        a = 2 * math.pi * k / _SKY_DIRS
        ca, sa = math.cos(a), math.sin(a)
        tmax = np.zeros(len(ys), np.float32)               # tan of the horizon elevation
        for rr in _SKY_RADII:
            r = max(1.0, rr * hp)
            yy = np.clip(np.rint(ys + r * sa).astype(np.int64), 0, hh - 1)
            xx = np.clip(np.rint(xs + r * ca).astype(np.int64), 0, ww - 1)
            d = math.hypot(round(r * ca), round(r * sa)) or 1.0
            np.maximum(tmax, H[yy, xx] / d, out=tmax)
        acc += 1.0 / (1.0 + tmax * tmax)                  # cos^2 of the horizon elevation
    out = np.ones(H.shape, np.float32)
    out[ys, xs] = acc / _SKY_DIRS
    return out


def _shade(fil: Filament, ridge_c, ridge_b, cov_c, cov_b, hole, ras: _Raster, rng, sky=None) -> np.ndarray:
    """BGR float32 0..1 raster of the scene under even light."""
    tr = fil.translucency
    if tr > 0:   # light scatters inside clear filament: softer shading
        sig = max(0.5, 0.08 * ras.s * tr)
        ridge_c = cv2.GaussianBlur(ridge_c, (0, 0), sig)
        ridge_b = cv2.GaussianBlur(ridge_b, (0, 0), sig)
    # A little directional light: flanks facing it brighter.
    gx = cv2.Sobel(ridge_c, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(ridge_c, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    tilt = np.clip((-0.6 * gx - 0.8 * gy) * ras.s * 0.05, -0.12, 0.12)
    top = (1 - fil.contrast) + fil.contrast * ridge_c + tilt * fil.contrast
    low = 0.8 * ((1 - fil.contrast) + fil.contrast * ridge_b)
    spec_c = fil.specular * ridge_c * ridge_c          # a broad sheen along each line (diffuse light)
    spec_b = 0.5 * fil.specular * ridge_b * ridge_b
    # Current layer where extruded and not missing; below it the previous layer, in shadow
    # inside defects; elsewhere the bed / chamber floor.
    a_c = cov_c.astype(np.float32) * (1.0 - hole)
    a_b = cv2.GaussianBlur(cov_b.astype(np.float32), (0, 0), max(0.6, 0.03 * ras.s))
    shadow = 1.0 - (1.0 - fil.shadow) * np.clip(cv2.GaussianBlur(hole, (0, 0), max(0.8, 0.05 * ras.s)) * 1.5, 0, 1)
    grain = rng.normal(1.0, 0.02, size=(ras.h // 4 + 1, ras.w // 4 + 1)).astype(np.float32)
    grain = cv2.resize(grain, (ras.w, ras.h), interpolation=cv2.INTER_LINEAR)
    out = np.empty((ras.h, ras.w, 3), np.float32)
    for ch in range(3):
        alb = fil.bgr[ch]
        cur = alb * top * grain + spec_c
        if tr > 0:
            cur = (1 - 0.3 * tr) * cur + 0.3 * tr * alb * low
        prev = (alb * low + spec_b) * shadow
        if sky is not None:
            # The floor of a groove between lines gets the sky it sees (`_sky_view`) plus one
            # bounce off the flanks that hide the rest: a flank, near vertical, sees about half
            # the sky and returns its albedo of it; through translucent flanks some light passes.
            t = 0.5 * tr
            prev = prev * (sky + (1.0 - sky) * (t + (1.0 - t) * 0.5 * alb))
        bed = BED_BGR[ch]
        under = a_b * prev + (1 - a_b) * bed * np.where(hole > 0, fil.shadow + 0.3, 1.0)
        out[:, :, ch] = a_c * cur + (1 - a_c) * under
    return out


def _to_frame(tex: np.ndarray, ras: _Raster, camera: CameraModel, pose: Pose, z: float, light: Light,
              fil: Filament, rng, full_frame: bool) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    W, H = camera.image_size
    corners = np.array([[ras.x0, ras.y0], [ras.x0 + ras.w / ras.s, ras.y0], [ras.x0 + ras.w / ras.s, ras.y0 + ras.h / ras.s],
                        [ras.x0, ras.y0 + ras.h / ras.s]])
    t = np.linspace(0, 1, 9)[:, None]
    edge = np.concatenate([corners[i] + (corners[(i + 1) % 4] - corners[i]) * t for i in range(4)])
    px = camera.project_xy(edge, z, pose)
    px = px[np.all(np.isfinite(px), axis=1)]
    u0, v0 = int(max(0, np.floor(px[:, 0].min()) - 4)), int(max(0, np.floor(px[:, 1].min()) - 4))
    u1, v1 = int(min(W, np.ceil(px[:, 0].max()) + 5)), int(min(H, np.ceil(px[:, 1].max()) + 5))
    bed_level = np.array(BED_BGR, np.float32) * 255.0
    if full_frame:
        sw, sh = W // 16 + 1, H // 16 + 1
        gs = _light_field(light, (np.arange(sw) + 0.5) * W / sw, (np.arange(sh) + 0.5) * H / sh, W, H)
        small = (gs[..., None] * bed_level * light.gain).clip(0, 255).astype(np.uint8)
        frame = cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)
    else:
        frame = np.empty((H, W, 3), np.uint8)
        frame[:] = np.clip(bed_level * light.gain, 0, 255).astype(np.uint8)
    if u1 <= u0 or v1 <= v0:
        return frame, (0, 0, 0, 0)
    rw, rh = u1 - u0, v1 - v0
    step = 8
    gu = np.arange(u0, u1 + step, step, dtype=float)
    gv = np.arange(v0, v1 + step, step, dtype=float)
    uu, vv = np.meshgrid(gu, gv)
    bed = camera.pixel_to_bed(np.column_stack([uu.ravel(), vv.ravel()]), pose, z)
    # Raster pixel i sits at bed x0 + i / s: the strokes are drawn there (_Raster.to_px).
    mx = ((bed[:, 0] - ras.x0) * ras.s).reshape(uu.shape).astype(np.float32)
    my = ((bed[:, 1] - ras.y0) * ras.s).reshape(uu.shape).astype(np.float32)
    gain = _light_field(light, gu, gv, W, H)
    # Upsample the coarse grids: node k sits at pixel u0 + k*step.
    big = (len(gu) - 1) * step + 1, (len(gv) - 1) * step + 1
    mx = cv2.resize(mx, big, interpolation=cv2.INTER_LINEAR)[:rh, :rw]
    my = cv2.resize(my, big, interpolation=cv2.INTER_LINEAR)[:rh, :rw]
    gain = cv2.resize(gain, big, interpolation=cv2.INTER_LINEAR)[:rh, :rw]
    roi = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=tuple(float(v) for v in BED_BGR))
    gain *= light.gain * 255.0
    roi = cv2.multiply(roi, cv2.merge([gain, gain, gain]))
    if light.blur_px > 0.05:
        roi = cv2.GaussianBlur(roi, (0, 0), light.blur_px)
    # Read noise plus a shot-noise term growing with brightness; cv2's RNG, seeded from ours.
    cv2.setRNGSeed(int(rng.integers(2**31 - 1)))
    noise = np.empty_like(roi)
    cv2.randn(noise, 0.0, 1.0)
    sig = cv2.sqrt(cv2.max(roi, 0.0))
    sig = cv2.addWeighted(sig, 0.04 * light.noise, sig, 0.0, light.noise)
    roi = cv2.add(roi, cv2.multiply(noise, sig))
    np.clip(roi, 0, 255, out=roi)
    frame[v0:v1, u0:u1] = roi.astype(np.uint8)
    return frame, (u0, v0, u1, v1)


def _light_field(light: Light, us: np.ndarray, vs: np.ndarray, W: int, H: int) -> np.ndarray:
    """Relative light at pixel columns `us` x rows `vs`: a linear gradient times vignetting."""
    m = float(max(W, H))
    uu, vv = np.meshgrid((np.asarray(us, float) - W / 2) / m, (np.asarray(vs, float) - H / 2) / m)
    a = math.radians(light.gradient_deg)
    grad = 1.0 + light.gradient * (uu * math.cos(a) + vv * math.sin(a))
    r2 = (uu ** 2 + vv ** 2) / (0.25 * (1 + (H / W) ** 2))
    vig = 1.0 - light.vignetting * r2
    return (grad * vig).astype(np.float32)
