"""The layer's dark regions as defects (the paper's detection, after the threshold): which dark
pieces are holes and which are the layer's texture, and the thin gaps along the lines.

`detect()` (detect.py) thresholds the layer against its normal look; here the dark mask becomes
defects: 8-connected components sized in mm at the local scale (`components`), judged by their
surroundings (a smooth ring, a neighbourhood that is not rough, a sharp edge:
`_smooth_surroundings`), with a second look inside dark regions rejected whole
(`_split_rejected`), pieces of one pore joined (`join_pieces`), and the thin gaps along the
toolpath sized by length and width (`thin_gaps`, `elongated_gaps`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from . import order
from .camera import CameraModel, Pose
from .segment import Segmentation

if TYPE_CHECKING:
    from .detect import DetectSettings

NOISE_FLOOR = 32.0        # gray levels: the texture test's level never counts as less than this above 0
JOIN_MAX_RATIO = 2.0      # _join_pieces: a joining region is at most this many times its pieces' area
GLINT_RATIO = 0.2         # a glint: brighter than the glint opening of the look by this fraction of (level + NOISE_FLOOR)
EDGE_MIN_PX = 5.0         # no edge is sharper than the optics allow: edge_mm never asks for less than this
DARK_LAYER = 64.0         # a layer darker than this (gray median): speculars dominate its look (_smooth_surroundings)
SCENE_TIMES = 10          # a dark region this many times a candidate's size beside it ...
SCENE_ROUGH = 0.8         # ... and this smooth inside (per mm, as texture_rough) is scenery, not layer (Scenery)
Z_P10 = 1.2816            # the 10th percentile of a normal lies this many sigmas below its median


def open_px(mm: float, px_per_mm: float) -> int:
    """The closing that removes dark lines thinner than `mm`: the nearest odd kernel, or none (0)
    where `mm` is under 2.5 px (below ~16 px/mm for 0.16 mm). The smallest closing, 3 px, would
    there fill dots of 0.2-0.3 mm, which are holes; valleys that thin are already blurred away."""
    return 0 if mm * px_per_mm < 2.5 else odd_px(mm, px_per_mm)

def odd_px(mm: float, px_per_mm: float) -> int:
    """A kernel `mm` across, in px: the nearest odd size, at least 3 (the same mm at every scale)."""
    return max(3, int(round((mm * px_per_mm - 1) / 2)) * 2 + 1)


@dataclass
class Defect:
    centroid_px: tuple[float, float]       # full-frame pixel
    x_mm: float                            # bed frame, on the layer plane
    y_mm: float
    area_px: int
    area_mm2: float
    bbox_px: tuple[int, int, int, int]     # x, y, w, h (full frame)
    bbox_mm: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax (bed)

    @property
    def size_mm(self) -> float:
        """Equivalent diameter."""
        return math.sqrt(4 * self.area_mm2 / math.pi)

    def to_dict(self) -> dict:
        return {
            "x_mm": round(self.x_mm, 3), "y_mm": round(self.y_mm, 3),
            "area_mm2": round(self.area_mm2, 4), "area_px": int(self.area_px),
            "centroid_px": [round(self.centroid_px[0], 1), round(self.centroid_px[1], 1)],
            "bbox_px": [int(v) for v in self.bbox_px],
            "size_mm": round(self.size_mm, 3),
        }


@dataclass
class Gap:
    """A thin elongated gap along the toolpath (sized by length and width, not by area)."""

    centroid_px: tuple[float, float]
    x_mm: float
    y_mm: float
    length_mm: float
    width_mm: float
    angle_deg: float                      # direction in the bed frame (degrees from +x)
    weight: int                           # what it adds to the layer's tally: ceil(length / gap_unit_mm)
    bbox_px: tuple[int, int, int, int]

    def to_dict(self) -> dict:
        return {"x_mm": round(self.x_mm, 3), "y_mm": round(self.y_mm, 3), "length_mm": round(self.length_mm, 3),
                "width_mm": round(self.width_mm, 3), "angle_deg": round(self.angle_deg, 1), "weight": self.weight,
                "centroid_px": [round(self.centroid_px[0], 1), round(self.centroid_px[1], 1)],
                "bbox_px": [int(v) for v in self.bbox_px]}


# ---- components -----------------------------------------------------------
def components(dark: np.ndarray, seg: Segmentation, camera: CameraModel, pose: Pose, z: float,
                s: DetectSettings, want_labels: bool = False, texture: np.ndarray | None = None,
                core: np.ndarray | None = None, look: np.ndarray | None = None,
                opened: np.ndarray | None = None) -> tuple[list[Defect], np.ndarray | None]:
    """`opened`: on a dark layer, the look after the glint opening (see _smooth_surroundings)."""
    defects, ids, lab, (bx, by) = _select(dark, seg, camera, pose, z, s, core)
    if texture is not None and defects:
        keep = _smooth_surroundings(texture, seg, lab, (bx, by), ids, defects, s, opened)
        defects, ids = [d for d, k in zip(defects, keep) if k], ids[keep]
    extra = None
    if look is not None and s.split_mm > 0 and lab.size:
        extra = _split_rejected(look, seg, lab, (bx, by), ids, s)
    if extra is not None:
        # Pieces of rejected dark regions that are holes of their own (a pore merged with the
        # soft dark side of the frame): judged like every other candidate.
        more, mids, mlab, (mx, my) = _select(extra, seg, camera, pose, z, s)
        if texture is not None and more:
            keep = _smooth_surroundings(texture, seg, mlab, (mx, my), mids, more, s, opened)
            more, mids = [d for d, k in zip(more, keep) if k], mids[keep]
    else:
        more = []
    if not want_labels:
        return defects + more, None
    out = np.zeros(dark.shape, np.int32)
    _paint(out, lab, (bx, by), ids, defects, seg.roi, 1)
    if more:
        _paint(out, mlab, (mx, my), mids, more, seg.roi, len(defects) + 1)
    return defects + more, out


def join_pieces(defects: list, labels: np.ndarray, joins: np.ndarray, look0: np.ndarray | None, look: np.ndarray,
                 seg: Segmentation, camera: CameraModel, pose: Pose, z: float) -> tuple[list, np.ndarray]:
    """Accepted pieces that one darker-than-the-look region holds (`joins`: the hysteresis'
    weak mask before its reach limit, and the glints the opening took out of `look0`) are one
    hole: a glint or a fainter stretch inside a pore neither splits it nor makes it count
    twice. The joined defect is the union of the pieces. Only pieces within 2 mm of each other
    (boxes grown by 1 mm overlap), looked at in that box: a region that leaves the box, or is
    much larger than its pieces, is no thin bridge and joins nothing."""
    pad = max(3, int(round(seg.px_per_mm)))
    H, W = labels.shape
    box = np.array([(d.bbox_px[0] - seg.roi[0] - pad, d.bbox_px[1] - seg.roi[1] - pad,
                     d.bbox_px[0] + d.bbox_px[2] - seg.roi[0] + pad, d.bbox_px[1] + d.bbox_px[3] - seg.roi[1] + pad)
                    for d in defects])
    parent = list(range(len(defects)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    near = (box[:, None, 0] < box[None, :, 2]) & (box[None, :, 0] < box[:, None, 2]) & \
           (box[:, None, 1] < box[None, :, 3]) & (box[None, :, 1] < box[:, None, 3])
    for i, j in zip(*np.nonzero(np.triu(near, 1))):
        parent[root(int(i))] = root(int(j))
    clusters: dict[int, list[int]] = {}
    for i in range(len(defects)):
        clusters.setdefault(root(i), []).append(i + 1)
    joined: list[list[int]] = []
    for cl in (c for c in clusters.values() if len(c) > 1):
        X0, Y0 = max(0, int(box[np.array(cl) - 1, 0].min())), max(0, int(box[np.array(cl) - 1, 1].min()))
        X1, Y1 = min(W, int(box[np.array(cl) - 1, 2].max())), min(H, int(box[np.array(cl) - 1, 3].max()))
        lab = labels[Y0:Y1, X0:X1]
        jm = cv2.bitwise_and(joins[Y0:Y1, X0:X1], seg.mask[Y0:Y1, X0:X1])
        if look0 is not None:
            lk = look[Y0:Y1, X0:X1]
            # a glint stands out of the sensor's noise too: on a dark layer 20 % of the level is noise
            lim = cv2.convertScaleAbs(lk, alpha=GLINT_RATIO, beta=GLINT_RATIO * NOISE_FLOOR)
            cv2.bitwise_or(jm, cv2.compare(cv2.subtract(look0[Y0:Y1, X0:X1], lk), lim, cv2.CMP_GT), dst=jm)
        jm[lab > 0] = 255
        n_j, jl = cv2.connectedComponents(jm, connectivity=8)
        edge = np.zeros(n_j, bool)       # regions that run out of the box (where the box is not the ROI's edge)
        for cut, line in ((X0 > 0, jl[:, 0]), (Y0 > 0, jl[0, :]), (X1 < W, jl[:, -1]), (Y1 < H, jl[-1, :])):
            if cut:
                edge[line] = True
        size = np.bincount(jl.ravel(), minlength=n_j)
        which = np.zeros(len(defects) + 1, np.int64)
        sel = lab > 0
        which[lab[sel]] = jl[sel]        # every pixel of a piece lies in one region
        groups: dict[int, list[int]] = {}
        for k in cl:
            groups.setdefault(int(which[k]), []).append(k)
        for j, g in groups.items():
            if len(g) > 1 and not edge[j] and size[j] <= JOIN_MAX_RATIO * sum(defects[k - 1].area_px for k in g):
                joined.append(g)
    if not joined:
        return defects, labels
    done = {k for g in joined for k in g}
    groups = {k: [k] for k in range(1, len(defects) + 1) if k not in done}
    groups.update({g[0]: g for g in joined})
    lut = np.zeros(len(defects) + 1, np.int32)
    out = []
    for g in sorted(groups.values()):
        lut[g] = len(out) + 1
        if len(g) == 1:
            out.append(defects[g[0] - 1])
            continue
        ds = [defects[k - 1] for k in g]
        a = np.array([d.area_px for d in ds], float)
        c = np.array([d.centroid_px for d in ds]).T @ a / a.sum()
        bed = camera.pixel_to_bed(c.reshape(1, 2), pose, z)[0]
        x0 = min(d.bbox_px[0] for d in ds)
        y0 = min(d.bbox_px[1] for d in ds)
        x1 = max(d.bbox_px[0] + d.bbox_px[2] for d in ds)
        y1 = max(d.bbox_px[1] + d.bbox_px[3] for d in ds)
        out.append(Defect(centroid_px=(float(c[0]), float(c[1])), x_mm=float(bed[0]), y_mm=float(bed[1]),
                          area_px=int(a.sum()), area_mm2=float(sum(d.area_mm2 for d in ds)),
                          bbox_px=(int(x0), int(y0), int(x1 - x0), int(y1 - y0)),
                          bbox_mm=(min(d.bbox_mm[0] for d in ds), min(d.bbox_mm[1] for d in ds),
                                   max(d.bbox_mm[2] for d in ds), max(d.bbox_mm[3] for d in ds))))
    return out, lut[labels]


def _paint(out: np.ndarray, lab: np.ndarray, origin, ids, defects, roi, first: int) -> None:
    """out = first + k on the pixels of component ids[k] of `lab` (at `origin` in the ROI), each
    painted within its own box: a few small windows instead of a lookup over the whole box."""
    ox, oy = origin
    for k, (cid, d) in enumerate(zip(ids, defects)):
        x, y, w, h = d.bbox_px
        x, y = x - roi[0], y - roi[1]
        out[y:y + h, x:x + w][lab[y - oy:y - oy + h, x - ox:x - ox + w] == cid] = first + k


def _split_rejected(look: np.ndarray, seg: Segmentation, lab: np.ndarray, origin, kept_ids, s: DetectSettings):
    """Dark regions rejected as a whole (too large, rough or soft-edged surroundings: the dark
    side of a vignetted frame, an out-of-focus object) may hold a hole that merged with them.
    Within each such region, the pixels much darker than a grey closing `split_mm` wide (a
    black top-hat: dark things narrower than split_mm, whatever the slow light around them)
    are candidates again. Returns a mask of those pixels in the ROI, or None."""
    bx, by = origin
    ppm = seg.px_per_mm
    n = int(lab.max()) + 1
    if n <= 1:
        return None
    areas = np.bincount(lab.ravel(), minlength=n)
    areas[0] = 0
    areas[np.asarray(kept_ids, np.int64)] = 0
    lo_px = s.area_px(ppm)[0]
    big = np.nonzero(areas >= 4 * lo_px)[0]
    if len(big) == 0:
        return None
    k = odd_px(s.split_mm, ppm)
    se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    H, W = look.shape
    extra = np.zeros((H, W), np.uint8)
    pad = k
    for cid in big:
        ys, xs = np.nonzero(lab == cid)
        x0, x1, y0, y1 = xs.min() + bx, xs.max() + bx + 1, ys.min() + by, ys.max() + by + 1
        X0, Y0, X1, Y1 = max(0, x0 - pad), max(0, y0 - pad), min(W, x1 + pad), min(H, y1 + pad)
        crop = look[Y0:Y1, X0:X1]
        closed = cv2.morphologyEx(crop, cv2.MORPH_CLOSE, se)
        dark = crop.astype(np.float32) < (1.0 - s.auto_contrast) * closed.astype(np.float32)
        comp = np.zeros_like(dark)
        comp[ys + by - Y0, xs + bx - X0] = True
        extra[Y0:Y1, X0:X1][dark & comp] = 255
    cv2.bitwise_and(extra, seg.mask, dst=extra)
    return extra if cv2.countNonZero(extra) else None


def _select(dark: np.ndarray, seg: Segmentation, camera: CameraModel, pose: Pose, z: float,
            s: DetectSettings, core: np.ndarray | None = None):
    """(defects, their component ids, label image of the dark pixels' box, that box's origin)."""
    bx, by, bw_, bh_ = cv2.boundingRect(dark)
    none = ([], np.zeros(0, np.int64), np.zeros((0, 0), np.int32), (0, 0))
    if bw_ == 0 or bh_ == 0:
        return none
    n, lab, st, cen = cv2.connectedComponentsWithStatsWithAlgorithm(
        np.ascontiguousarray(dark[by:by + bh_, bx:bx + bw_]), 8, cv2.CV_32S, cv2.CCL_GRANA)
    if n <= 1:
        return none
    ids = np.arange(1, n)
    st, cen = st[1:].copy(), cen[1:] + (bx, by)
    cored = None
    if core is not None:
        cc = core[by:by + bh_, bx:bx + bw_]
        cored = np.bincount(lab[cc > 0], minlength=n)[1:] > 0
    st[:, 0] += bx
    st[:, 1] += by
    areas = st[:, cv2.CC_STAT_AREA].astype(float)
    lo_px, hi_px = s.area_px(seg.px_per_mm)
    explicit = s.min_area_px is not None or s.max_area_px is not None
    if explicit:
        sel = (areas >= lo_px) & (areas <= hi_px)
    else:  # generous pixel prefilter; the exact test is in mm^2 with the local scale below
        sel = (areas >= 0.5 * lo_px) & (areas <= 2.0 * hi_px)
    if cored is not None:
        sel &= cored
    if not np.any(sel):
        return [], np.zeros(0, np.int64), lab, (bx, by)
    st, cen, areas, ids = st[sel], cen[sel] + seg.offset, areas[sel], ids[sel]
    bed = camera.pixel_to_bed(cen, pose, z)
    scale2 = _local_scale2(camera, pose, z, bed)
    area_mm2 = areas / scale2
    if not explicit:
        a_lo, a_hi = s.area_mm2
        ok = (area_mm2 >= a_lo) & (area_mm2 <= a_hi)
        st, cen, areas, bed, area_mm2, ids = st[ok], cen[ok], areas[ok], bed[ok], area_mm2[ok], ids[ok]
    if len(st) == 0:
        return [], np.zeros(0, np.int64), lab, (bx, by)
    x, y, bw, bh = (st[:, i].astype(float) + (seg.roi[0] if i == 0 else seg.roi[1] if i == 1 else 0) for i in range(4))
    corners = np.concatenate([np.column_stack([x, y]), np.column_stack([x + bw, y]),
                              np.column_stack([x + bw, y + bh]), np.column_stack([x, y + bh])])
    cb = camera.pixel_to_bed(corners, pose, z).reshape(4, -1, 2)
    out = []
    for i in range(len(st)):
        out.append(Defect(
            centroid_px=(float(cen[i, 0]), float(cen[i, 1])),
            x_mm=float(bed[i, 0]), y_mm=float(bed[i, 1]),
            area_px=int(areas[i]), area_mm2=float(area_mm2[i]),
            bbox_px=(int(x[i]), int(y[i]), int(bw[i]), int(bh[i])),
            bbox_mm=(float(cb[:, i, 0].min()), float(cb[:, i, 1].min()), float(cb[:, i, 0].max()), float(cb[:, i, 1].max())),
        ))
    return out, ids, lab, (bx, by)


def _gap_of(pts: np.ndarray, area_px: int, origin, seg: Segmentation, camera: CameraModel, pose: Pose, z: float,
            s: DetectSettings, lines, bbox) -> Gap | None:
    """A Gap from a component's pixels (ROI coords) when it is long and elongated enough."""
    ppm = seg.px_per_mm
    (cx, cy), (w1, h1), ang = cv2.minAreaRect(pts.astype(np.float32))
    length_px = max(w1, h1) + 1.0
    width_px = max(1.0, area_px / length_px)
    if length_px < s.gap_min_mm * ppm or length_px < s.gap_elongation * width_px:
        return None
    full = np.array([[cx + origin[0] + seg.roi[0], cy + origin[1] + seg.roi[1]]])
    a = math.radians(ang if w1 >= h1 else ang + 90.0)
    end = full + np.array([[math.cos(a), math.sin(a)]]) * (length_px / 2)
    bed = camera.pixel_to_bed(np.vstack([full, end]), pose, z)
    c_mm, e_mm = bed[0], bed[1]
    half = float(np.hypot(*(e_mm - c_mm)))
    scale = half / (length_px / 2)
    bed_ang = math.degrees(math.atan2(e_mm[1] - c_mm[1], e_mm[0] - c_mm[0])) % 180.0
    if lines is not None and len(lines):
        vx, vy = lines.x1 - lines.x0, lines.y1 - lines.y0
        t = np.clip(((c_mm[0] - lines.x0) * vx + (c_mm[1] - lines.y0) * vy) / np.maximum(vx * vx + vy * vy, 1e-12), 0, 1)
        k = int(np.argmin(np.hypot(lines.x0 + t * vx - c_mm[0], lines.y0 + t * vy - c_mm[1])))
        la = math.degrees(math.atan2(vy[k], vx[k])) % 180.0
        if min(abs(la - bed_ang), 180.0 - abs(la - bed_ang)) > s.gap_angle_deg:
            return None                       # across the lines: not a gap between them
    L_mm = 2 * half
    return Gap((float(full[0, 0]), float(full[0, 1])), float(c_mm[0]), float(c_mm[1]), float(L_mm), float(width_px * scale),
               float(bed_ang), int(math.ceil(L_mm / s.gap_unit_mm)), bbox)


def _lines_of(coverage):
    if coverage is None:
        return None
    from .render import Strokes

    return Strokes.of(coverage).extruding()


def elongated_gaps(labels, defects, seg, camera, pose, z, s, coverage) -> list:
    """(index, Gap) for each detected defect that is a long narrow gap."""
    out, lines = [], None
    for k, d in enumerate(defects):
        x, y, w, h = d.bbox_px
        if max(w, h) < 0.7 * s.gap_min_mm * seg.px_per_mm:
            continue
        if lines is None:
            lines = _lines_of(coverage) if coverage is not None else False
        x0, y0 = x - seg.roi[0], y - seg.roi[1]
        ys, xs = np.nonzero(labels[y0:y0 + h, x0:x0 + w] == k + 1)
        g = _gap_of(np.column_stack([xs, ys]), d.area_px, (x0, y0), seg, camera, pose, z, s,
                    lines if lines is not False else None, d.bbox_px)
        if g is not None:
            out.append((k, g))
    return out


def thin_gaps(thin: np.ndarray, seg: Segmentation, camera: CameraModel, pose: Pose, z: float, s: DetectSettings,
          coverage=None, texture: np.ndarray | None = None, paint: np.ndarray | None = None,
          opened: np.ndarray | None = None) -> list[Gap]:
    """Thin dark pieces that are long (>= gap_min_mm) and elongated; with the layer's lines
    (coverage), only those running along the nearest line; with `texture`, only where the
    layer around them looks like a layer (the same test as for holes). `paint` (ROI, int32):
    gets k+1 on the pixels of the k-th gap returned (for scoring a gap by what it covers)."""
    cv2.bitwise_and(thin, seg.mask, dst=thin)
    bx, by, bw, bh = cv2.boundingRect(thin)
    if bw == 0 or bh == 0:
        return []
    n, lab, st, cen = cv2.connectedComponentsWithStats(np.ascontiguousarray(thin[by:by + bh, bx:bx + bw]), connectivity=8)
    L_min = s.gap_min_mm * seg.px_per_mm
    cand = [i for i in range(1, n) if max(st[i, 2], st[i, 3]) >= 0.7 * L_min and st[i, 4] >= 0.5 * L_min]
    lines = _lines_of(coverage) if cand else None
    out: list[Gap] = []
    ids = []
    for i in cand:
        x, y, w, h = st[i, 0], st[i, 1], st[i, 2], st[i, 3]
        ys, xs = np.nonzero(lab[y:y + h, x:x + w] == i)
        g = _gap_of(np.column_stack([xs + x, ys + y]), int(st[i, 4]), (bx, by), seg, camera, pose, z, s, lines,
                    (int(x + bx + seg.roi[0]), int(y + by + seg.roi[1]), int(w), int(h)))
        if g is not None:
            out.append(g)
            ids.append(i)
    if texture is not None and out:
        keep = _smooth_surroundings(texture, seg, lab, (bx, by), np.array(ids), out, s, opened)
        out = [g for g, k in zip(out, keep) if k]
        ids = [i for i, k in zip(ids, keep) if k]
    if paint is not None and out:
        lut = np.zeros(n, np.int32)
        lut[ids] = np.arange(1, len(ids) + 1, dtype=np.int32)
        paint[by:by + bh, bx:bx + bw] = lut[lab]
    return out


def _window(seg: Segmentation, d, r: int, shape) -> tuple[int, int, int, int]:
    """(X0, Y0, X1, Y1): a candidate's box grown by r px, in the ROI of `shape`."""
    H, W = shape
    x, y, w, h = d.bbox_px
    x -= seg.roi[0]
    y -= seg.roi[1]
    return max(0, x - r), max(0, y - r), min(W, x + w + r + 1), min(H, y + h + r + 1)


def _labels_in(lab: np.ndarray, origin, window) -> tuple[tuple[slice, slice], np.ndarray]:
    """The part of the label image `lab` (its box at `origin` in the ROI) inside `window`: the
    window's slices it covers, and its labels there (empty where they do not overlap)."""
    X0, Y0, X1, Y1 = window
    bx, by = origin
    lx0, ly0 = max(X0, bx), max(Y0, by)
    lx1, ly1 = max(lx0, min(X1, bx + lab.shape[1])), max(ly0, min(Y1, by + lab.shape[0]))
    return (slice(ly0 - Y0, ly1 - Y0), slice(lx0 - X0, lx1 - X0)), lab[ly0 - by:ly1 - by, lx0 - bx:lx1 - bx]


def ring_of(seg: Segmentation, lab: np.ndarray, origin, cid: int, d, r1: int, r2: int, shape) -> tuple:
    """A candidate's window (X0, Y0, X1, Y1) in the ROI of `shape`, its own pixels there (`sub`,
    0/255) and its ring on the layer's mask (`ring`, 0/1): r1 < distance <= r2 px from its edge."""
    X0, Y0, X1, Y1 = _window(seg, d, r2, shape)
    sub = np.zeros((Y1 - Y0, X1 - X0), np.uint8)
    at, win = _labels_in(lab, origin, (X0, Y0, X1, Y1))
    sub[at] = (win == cid).view(np.uint8) * 255
    dist = cv2.distanceTransform(cv2.bitwise_not(sub), cv2.DIST_L2, 3)
    ring = ((dist > r1) & (dist <= r2)).view(np.uint8)
    cv2.bitwise_and(ring, seg.mask[Y0:Y1, X0:X1], dst=ring)
    return (X0, Y0, X1, Y1), sub, ring


def neighbourhood_of(seg: Segmentation, lab: np.ndarray, origin, d, r1: int, r3: int, shape) -> tuple:
    """The window r3 px around a candidate's box in the ROI of `shape`, and there the layer's
    pixels away from every dark candidate and its rim (r1): where its texture is measured. (The
    window around the box, not an exact ring: cheaper, and the same at this scale.)"""
    X0, Y0, X1, Y1 = _window(seg, d, r3, shape)
    others = np.zeros((Y1 - Y0, X1 - X0), np.uint8)
    at, win = _labels_in(lab, origin, (X0, Y0, X1, Y1))
    others[at] = (win > 0).view(np.uint8)
    others = cv2.dilate(others, np.ones((2 * r1 + 1, 2 * r1 + 1), np.uint8))   # itself, the others, their rims
    return (X0, Y0, X1, Y1), (others == 0) & (seg.mask[Y0:Y1, X0:X1] > 0)


def grad_mag(crop: np.ndarray) -> np.ndarray:
    """Sobel gradient magnitude per pixel (gray levels per pixel), float32."""
    f = crop.astype(np.float32)
    return cv2.magnitude(cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3)) / 8.0


def _smooth_surroundings(look: np.ndarray, seg: Segmentation, lab: np.ndarray, origin, ids, defects,
                         s: DetectSettings, opened: np.ndarray | None = None) -> np.ndarray:
    """For each candidate: does the layer around it (a ring `ring_mm` from its edge, on the
    mask) look like a smooth layer? Spread (std) over median <= `ring_cov`, or (a bright layer)
    the candidate deeper below the ring than its low side over `ring_low`; and the wider
    neighbourhood (out to `texture_mm`, without the other dark candidates) is not rough: its
    median gradient over (its level + NOISE_FLOOR) <= `texture_rough` per mm. A dark spot in a
    rough, glittery or ridged zone is the zone's texture, not a hole.

    `opened` given (a dark layer, gray median under DARK_LAYER; `look` after the glint opening):
    speculars (glints, a side light's sheen along the ridges) are as bright on black filament as
    on white, so on a dark layer they are most of the look's variation, and they only ever add
    light. There the ring's spread is its low side, (median - 10th percentile) / Z_P10, and a
    hole stands out from it by its own depth: spread <= `ring_cov_dark` x (ring median -
    candidate median), not a fraction of the low level (where noise and speculars make every
    ratio large); the roughness is measured on `opened`, the diffuse layer.

    The ring leaves out the scenery beside a candidate (`Scenery`): a dark region ten times its
    size and smooth inside, a defocused object such as the tool at the frame's edge, is not
    the layer around it."""
    r1 = max(1, int(round(s.ring_mm[0] * seg.px_per_mm)))
    r2 = max(r1 + 2, int(round(s.ring_mm[1] * seg.px_per_mm)))
    r3 = max(r2 + 2, int(round(s.texture_mm * seg.px_per_mm))) if s.texture_mm > 0 else r2
    k5 = np.ones((5, 5), np.uint8)
    H, W = look.shape
    keep = np.ones(len(ids), bool)
    scenery = Scenery(look, seg, lab, origin)
    for i, (cid, d) in enumerate(zip(ids, defects)):
        (X0, Y0, X1, Y1), sub, ring = scenery.ring(cid, d, r1, r2)
        vals = look[Y0:Y1, X0:X1][ring > 0]
        if len(vals) < 12:
            continue                      # nothing around it to compare with: keep (say so below)
        med = median_u8(look[Y0:Y1, X0:X1], ring)
        inside = median_u8(look[Y0:Y1, X0:X1], sub)
        cov = s.ring_cov
        if opened is not None and s.ring_cov > 0 and s.ring_cov_dark > 0:
            # a dark layer: the low side of the ring against the candidate's depth (above)
            spread = low_side(vals, med)
            ref, cov = max(med - inside, 0.0), s.ring_cov_dark
        else:
            if s.ring_spread == "iqr":
                q1, q3 = np.percentile(vals, (25, 75))
                spread = float(q3 - q1) / 1.349              # the std of a normal with that IQR: glints are outliers
            else:
                spread = float(vals.std())
            # relative to the ring's median (ring_vs "median"), or to the candidate's own contrast
            # against the ring ("contrast": the surroundings vary much less than the hole stands out)
            ref = med if s.ring_vs == "median" else max(med - inside, 0.0)
        if med <= 0 or (cov > 0 and spread > cov * ref and not _deep_below_low_side(vals, med, inside, opened, s)):
            keep[i] = False
            continue
        if s.ring_contrast > 0 and inside > (1 - s.ring_contrast) * med:
            keep[i] = False
            continue
        if s.edge_mm > 0 and med > inside:
            # Edge width = contrast / edge gradient: a hole has a sharp edge (camera blur), the
            # dark side of a vignetted or defocused frame a soft one.
            gm = grad_mag(look[Y0:Y1, X0:X1])
            band = cv2.subtract(cv2.dilate(sub, k5), cv2.erode(sub, k5))
            g = gm[band > 0]
            if len(g) and (med - inside) / max(float(order.percentile(g, 75)), 1e-3) > max(s.edge_mm * seg.px_per_mm, EDGE_MIN_PX):
                keep[i] = False
                continue
        # last: only candidates that pass everything else pay for the wider window
        if r3 > r2 and s.texture_rough > 0:
            # The neighbourhood's texture at the mm scale, away from every dark candidate: its
            # median gradient relative to its level (per mm, the same at every scale). A
            # glittery zone is rough there; a smooth layer with a pore, or with the slow dark
            # side of a vignetted frame beside it, is not.
            (X0, Y0, X1, Y1), sel = neighbourhood_of(seg, lab, origin, d, r1, r3, (H, W))
            if int(sel.sum()) >= 50:
                tl = look if opened is None else opened       # a dark layer: without its speculars
                gm = grad_mag(tl[Y0:Y1, X0:X1])
                lvl = median_u8(tl[Y0:Y1, X0:X1], sel.view(np.uint8))
                # + NOISE_FLOOR: on a dark layer the sensor's noise, which does not scale with the
                # level, would read as roughness
                if float(order.median(gm[sel])) * seg.px_per_mm > s.texture_rough * (lvl + NOISE_FLOOR):
                    keep[i] = False
    return keep


class Scenery:
    """The dark regions beside a candidate that are scenery, not layer: at least SCENE_TIMES
    its size and smooth inside (median gradient per mm over level + NOISE_FLOOR <= SCENE_ROUGH:
    defocused, like the tool at the edge of a head camera's frame). Such a region would make the ring around a pore beside it read
    rough; it is not the layer the ring is meant to measure. A rough dark zone of the layer
    (a glittery or ridged patch) is not scenery: the pores and specks beside it are judged
    with it. Areas and roughness are computed once per region, only where asked."""

    def __init__(self, look: np.ndarray, seg: Segmentation, lab: np.ndarray, origin):
        self.look, self.seg, self.lab, self.origin = look, seg, lab, origin
        self._areas: np.ndarray | None = None
        self._smooth: dict[int, bool] = {}

    def _is_smooth(self, o: int) -> bool:
        if o not in self._smooth:
            ys, xs = np.nonzero(self.lab == o)
            bx, by = self.origin
            y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
            m = self.lab[y0:y1, x0:x1] == o
            cut = self.look[y0 + by:y1 + by, x0 + bx:x1 + bx]
            rough = float(order.median(grad_mag(cut)[m])) * self.seg.px_per_mm / (median_u8(cut, m.view(np.uint8)) + NOISE_FLOOR)
            self._smooth[o] = rough <= SCENE_ROUGH
        return self._smooth[o]

    def ring(self, cid: int, d, r1: int, r2: int) -> tuple:
        """`ring_of` without the scenery beside the candidate (and its rim, r1), unless that
        would leave fewer than 12 ring pixels."""
        (X0, Y0, X1, Y1), sub, ring = ring_of(self.seg, self.lab, self.origin, cid, d, r1, r2, self.look.shape)
        scene = self.around(cid, (X0, Y0, X1, Y1))
        if scene is not None:
            left = cv2.subtract(ring, cv2.dilate(scene, np.ones((2 * r1 + 1, 2 * r1 + 1), np.uint8)))
            if cv2.countNonZero(left) >= 12:
                ring = left
        return (X0, Y0, X1, Y1), sub, ring

    def around(self, cid: int, window) -> np.ndarray | None:
        """0/1 mask (the window's shape) of the scenery in `window` (X0, Y0, X1, Y1: ROI px), or None."""
        X0, Y0, X1, Y1 = window
        at, win = _labels_in(self.lab, self.origin, window)
        if win.size == 0:
            return None
        others = np.unique(win)
        if len(others) <= 2:                       # 0 and the candidate itself: nothing beside it
            return None
        if self._areas is None:
            self._areas = np.bincount(self.lab.ravel())
        big = [int(o) for o in others if o and o != cid and self._areas[o] >= SCENE_TIMES * self._areas[cid]]
        big = [o for o in big if self._is_smooth(o)]
        if not big:
            return None
        out = np.zeros((Y1 - Y0, X1 - X0), np.uint8)
        out[at] = np.isin(win, big).view(np.uint8)
        return out


def low_side(vals: np.ndarray, med: float) -> float:
    """A ring's low-side spread: (median - 10th percentile) / Z_P10, the sigma of its dark side
    (glints and specular streaks only add light: they do not move it)."""
    return (med - float(order.percentile(vals.astype(np.float32), 10))) / Z_P10


def _deep_below_low_side(vals: np.ndarray, med: float, inside: float, opened, s: DetectSettings) -> bool:
    """A bright layer's ring rougher than `ring_cov` still passes when the candidate lies deeper
    below the ring's median than its low side over `ring_low` (0.3: 3.3 sigmas): a streak or a
    glint beside a pore makes the ring's std large, not its dark side. (A dark layer judges by
    the low side anyway.)"""
    if s.ring_low <= 0 or opened is not None:
        return False
    return low_side(vals, med) <= s.ring_low * max(med - inside, 0.0)


def median_u8(img: np.ndarray, mask: np.ndarray) -> float:
    """np.median of the uint8 `img` where `mask` is set, from its histogram (exact: the middle
    value, or the mean of the two middle ones; no sort of the pixels)."""
    c = np.cumsum(cv2.calcHist([img], [0], mask, [256], [0, 256]).ravel())
    n = int(c[-1])
    if n == 0:
        return float("nan")
    lo = int(np.searchsorted(c, (n - 1) // 2 + 1))     # the value at rank (n - 1) // 2
    hi = int(np.searchsorted(c, n // 2 + 1))           # ... and at rank n // 2
    return (lo + hi) / 2.0


def _local_scale2(camera: CameraModel, pose: Pose, z: float, bed_xy: np.ndarray) -> np.ndarray:
    """px^2 per mm^2 at each bed point (the Jacobian determinant of the projection there)."""
    d = 0.25
    n = len(bed_xy)
    pts = np.concatenate([bed_xy, bed_xy + (d, 0), bed_xy + (0, d)])
    px = camera.project_xy(pts, z, pose)
    p0, px_, py_ = px[:n], px[n:2 * n], px[2 * n:]
    jx, jy = (px_ - p0) / d, (py_ - p0) / d
    return np.abs(jx[:, 0] * jy[:, 1] - jx[:, 1] * jy[:, 0])


# ---- the bed seen through the layer -----------------------------------------
BED_T = 0.5               # bed_through: a pixel whose chroma lies nearer the bed's than the layer's
BED_L_TOL = 0.25          # ... and whose lightness is the bed's within this fraction of the layer's


def bed_through(image: np.ndarray, seg: Segmentation, dark: np.ndarray, s: "DetectSettings") -> np.ndarray | None:
    """Where the bed itself shows through the layer (a hole or gap in a first layer): pixels of
    the bed's colour, not the layer's. Gray misses them where the bed is about as bright as the
    filament (green on light blue: 19 % darker, under the contrast floor). The bed's colour is
    read 1.5-3 mm outside the outline; nothing is marked unless it differs from the layer's by
    `bed_chroma` (Lab a*b*), so where lower layers of the same filament surround the part, or
    the frame is the layer, this does nothing. The layer's edge is translucent over about a line
    width: the pass starts `nozzle_mm` + 2 px (the camera's blur) inside the mask. Returns a
    mask over the ROI (0/255) of such pixels not already dark, or None."""
    if s.bed_chroma <= 0 or image.ndim != 3:
        return None
    x0, y0, x1, y1 = seg.roi
    H, W = image.shape[:2]
    ppm = seg.px_per_mm
    out_px = int(math.ceil(3.0 * ppm))
    X0, Y0, X1, Y1 = max(0, x0 - out_px), max(0, y0 - out_px), min(W, x1 + out_px), min(H, y1 + out_px)
    if (X0, Y0, X1, Y1) == (x0, y0, x1, y1) and (x0, y0, x1, y1) == (0, 0, W, H):
        return None                                        # the frame is the layer: no bed in view
    # The bed's and the layer's colour from every f-th pixel (colour is smooth, and medians of a
    # few thousand samples need no full resolution), so a frame where they do not differ costs little.
    f = max(1, int(ppm // 4))
    small_lab = cv2.cvtColor(np.ascontiguousarray(image[Y0:Y1:f, X0:X1:f]), cv2.COLOR_BGR2LAB)
    hs, ws = small_lab.shape[:2]
    # the grid's points inside the ROI, and the ROI pixels they fall on
    i0, j0 = -(-(y0 - Y0) // f), -(-(x0 - X0) // f)
    i1, j1 = min(hs, -(-(y1 - Y0) // f)), min(ws, -(-(x1 - X0) // f))
    oy, ox = Y0 + i0 * f - y0, X0 + j0 * f - x0

    def on_grid(m: np.ndarray) -> np.ndarray:
        g = np.zeros((hs, ws), np.uint8)
        g[i0:i1, j0:j1] = m[oy::f, ox::f][:i1 - i0, :j1 - j0]
        return g

    small_in = on_grid(seg.layer_mask)
    dist = cv2.distanceTransform(cv2.bitwise_not(small_in), cv2.DIST_L2, 3) * f
    band = ((dist > 1.5 * ppm) & (dist <= 3.0 * ppm)).view(np.uint8)
    small_mask = cv2.erode(on_grid(seg.mask), np.ones((3, 3), np.uint8))
    if int(band.sum()) < 20 or int(small_mask.sum()) < 20:
        return None
    planes = cv2.split(small_lab)
    bed = [median_u8(c, band) for c in planes]
    lay = [median_u8(c, small_mask) for c in planes]
    da, db = lay[1] - bed[1], lay[2] - bed[2]
    n2 = da * da + db * db
    if n2 < s.bed_chroma ** 2:
        return None
    k = 2 * (int(round(s.nozzle_mm * ppm)) + 2) + 1
    inner = cv2.erode(seg.mask, np.ones((k, k), np.uint8))
    if not inner.any():
        return None
    lab = cv2.cvtColor(image[y0:y1, x0:x1], cv2.COLOR_BGR2LAB)
    # t: 0 at the bed's chroma, 1 at the layer's (a projection onto the line between them)
    t = ((lab[..., 1].astype(np.float32) - bed[1]) * da + (lab[..., 2].astype(np.float32) - bed[2]) * db) / n2
    L = lab[..., 0].astype(np.float32)
    near = (t < BED_T) & (np.abs(L - bed[0]) <= BED_L_TOL * max(lay[0], 1.0)) & (inner > 0) & (dark == 0)
    return near.view(np.uint8) * 255 if near.any() else None
