"""Finding the target's squares in a photo: dark or light blobs grown into the grid."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ...errors import CalibrationError
from .intrinsics import to_gray
from .target import TargetSpec


@dataclass
class TargetDetection:
    pixels: np.ndarray | None        # (N, 2) square centroids in feature order, or None
    reason: str = ""
    polarity: str = ""               # "light" (squares brighter than the bed) or "dark"
    areas: np.ndarray | None = None  # px^2 per feature


def _blobs(gray: np.ndarray, light: bool, px_mm: float | None, spec: TargetSpec):
    g = gray.astype(np.float32)
    h, w = g.shape
    if px_mm:
        k = int(max(15, 2.5 * spec.pitch_mm * px_mm)) | 1
        close = int(max(1, round(0.6 * spec.nozzle * 1.5 * px_mm)))
    else:
        k, close = int(max(15, w // 8)) | 1, 1
    bg = cv2.blur(g, (k, k))
    diff = (g - bg) if light else (bg - g)
    diff = cv2.GaussianBlur(diff, (0, 0), max(0.8, min(2.0, close / 4)))  # noise only: the closing bridges the grooves
    d8 = cv2.normalize(np.clip(diff, 0, None), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    _, binary = cv2.threshold(d8, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    if close > 1:  # printed lines leave grooves: close them so a square is one blob
        binary = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_RECT, (close, close)))
    n, labels, stats, cents = cv2.connectedComponentsWithStats(binary, connectivity=8)
    keep = []
    amin = 30 if not px_mm else max(20.0, 0.15 * (spec.square_mm * px_mm) ** 2)
    amax = 0.05 * h * w if not px_mm else 6.0 * (spec.square_mm * spec.marker_scale * px_mm) ** 2
    for i in range(1, n):
        x, y, bw, bh, a = stats[i]
        if a < amin or a > amax or x <= 1 or y <= 1 or x + bw >= w - 1 or y + bh >= h - 1:
            continue
        if a / float(bw * bh) < 0.35 or max(bw, bh) > 3.5 * min(bw, bh):
            continue
        keep.append(i)
    if not keep:
        return np.zeros((0, 2)), np.zeros(0)
    # centroid weighted by coverage: (gray - local bed level) / (print level - bed level), one
    # level each per blob, so edge pixels count by how much of them the square covers and a
    # background that varies across the grid does not pull the centroid
    pts, areas = [], []
    sign = 1.0 if light else -1.0
    grow = cv2.getStructuringElement(cv2.MORPH_RECT, (5, 5))
    for i in keep:
        x, y, bw, bh, a = stats[i]
        pad = max(4, int(0.25 * max(bw, bh)))
        x0, y0, x1, y1 = max(0, x - pad), max(0, y - pad), min(w, x + bw + pad), min(h, y + bh + pad)
        own = (labels[y0:y1, x0:x1] == i).astype(np.uint8)
        near = cv2.dilate(own, grow)
        ring = (cv2.dilate(near, grow) > 0) & (near == 0) & (labels[y0:y1, x0:x1] == 0)
        patch = g[y0:y1, x0:x1] * sign
        if ring.sum() < 8:
            continue
        lo = float(np.median(patch[ring]))
        hi = float(np.percentile(patch[own > 0], 75))
        if hi - lo <= 1e-3:
            continue
        wgt = np.clip((patch - lo) / (hi - lo), 0, 1) * near
        mom = cv2.moments(wgt.astype(np.float32), binaryImage=False)
        if mom["m00"] <= 0:
            continue
        pts.append((x0 + mom["m10"] / mom["m00"], y0 + mom["m01"] / mom["m00"]))
        areas.append(float(a))
    return np.array(pts), np.array(areas)


def _predict(src: np.ndarray, dst: np.ndarray, at: tuple[int, int]) -> np.ndarray | None:
    """Image position of grid index `at` from nearby assigned ones: a homography when the
    points span two rows and two columns of at least two each (never three-collinear-only), else affine."""
    _, ci = np.unique(src[:, 0], return_counts=True)
    _, cj = np.unique(src[:, 1], return_counts=True)
    if (ci >= 2).sum() >= 2 and (cj >= 2).sum() >= 2:
        H, _ = cv2.findHomography(src, dst, 0)
        if H is not None and np.all(np.isfinite(H)):
            return cv2.perspectiveTransform(np.array([[at]], float), H)[0, 0]
    if len(src) < 3 or np.linalg.matrix_rank(src - src.mean(0)) < 2:
        return None
    A, *_ = np.linalg.lstsq(np.column_stack([src, np.ones(len(src))]), dst, rcond=None)
    return np.array([at[0], at[1], 1.0]) @ A


def _grow_grid(pts: np.ndarray, marker: int, spec: TargetSpec, mirrored: bool) -> np.ndarray | None:
    """Assign blobs to grid indices, starting at the marker and growing outwards."""
    mi, mj = spec.marker
    d = np.linalg.norm(pts - pts[marker], axis=1)
    d[marker] = np.inf
    near = np.argsort(d)[:3]
    if not np.all(np.isfinite(d[near])):
        return None
    # two of the three nearest sit on a line through the marker: the x neighbours
    best = None
    for a, b in ((0, 1), (0, 2), (1, 2)):
        u, v = pts[near[a]] - pts[marker], pts[near[b]] - pts[marker]
        cosang = float(np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v)))
        if best is None or cosang < best[0]:
            best = (cosang, a, b)
    if best[0] > -0.8:
        return None
    c = [x for x in range(3) if x not in best[1:]][0]
    pa, pb, pc = near[best[1]], near[best[2]], near[c]
    vy = pts[pc] - pts[marker]
    ua = pts[pa] - pts[marker]
    cross = ua[0] * vy[1] - ua[1] * vy[0]
    # seen from above, bed +x to +y turns clockwise in image coordinates (y down): cross < 0
    if (cross < 0) != (not mirrored):
        pa, pb = pb, pa
    # +y neighbour: grid (mi, mj+1) if the marker is on the bottom row, else it could be either side
    assign = {(mi, mj): marker, (mi + 1, mj): pa, (mi - 1, mj): pb}
    yj = mj + 1 if mj + 1 < spec.rows else mj - 1
    if yj != mj + 1:  # marker on the top row: the lone neighbour is -y, and the handedness flips
        assign = {(mi, mj): marker, (mi - 1, mj): pa, (mi + 1, mj): pb}
    assign[(mi, yj)] = pc
    for key in list(assign):
        if not (0 <= key[0] < spec.cols and 0 <= key[1] < spec.rows):
            return None
    used = set(assign.values())
    pitch_px = float(np.median([np.linalg.norm(pts[v] - pts[marker]) for k, v in assign.items() if k != (mi, mj)]))
    todo = True
    while todo:
        todo = False
        known = np.array(list(assign.keys()), float)
        kpts = np.array([pts[v] for v in assign.values()])
        for j in range(spec.rows):
            for i in range(spec.cols):
                if (i, j) in assign:
                    continue
                dist = np.abs(known - (i, j)).sum(1)
                if dist.min() > 1:
                    continue
                order = np.argsort(np.linalg.norm(known - (i, j), axis=1))[:9]
                q = _predict(known[order], kpts[order], (i, j))
                if q is None:
                    continue
                dd = np.linalg.norm(pts - q, axis=1)
                k = int(np.argmin(dd))
                if dd[k] < 0.3 * pitch_px and k not in used:
                    assign[(i, j)] = k
                    used.add(k)
                    todo = True
    if len(assign) != spec.count:
        return None
    return np.array([assign[(i, j)] for i, j in spec.grid()])


def find_target(image: np.ndarray, spec: TargetSpec, px_per_mm: float | None = None) -> TargetDetection:
    """The target's square centroids in one image, in feature order (or a reason why not).

    Squares may be lighter or darker than the bed (both are tried). The marker
    square is the one about marker_scale^2 larger than the median.
    """
    try:
        gray = to_gray(image)
    except CalibrationError as exc:
        return TargetDetection(None, str(exc))
    if float(gray.std()) < 2.0:
        return TargetDetection(None, "blank image")
    reasons = []
    for light in (True, False):
        pts, areas = _blobs(gray, light, px_per_mm, spec)
        if len(pts) < spec.count:
            reasons.append(f"{len(pts)} {'light' if light else 'dark'} blobs")
            continue
        # the dots are the largest group of similar areas; the marker ~scale^2 times their area
        logs = np.log(areas)
        counts = [(np.abs(logs - la) < 0.35).sum() for la in logs]
        dot_area = float(np.median(areas[np.abs(logs - logs[int(np.argmax(counts))]) < 0.35]))
        ratio = areas / dot_area
        s2 = spec.marker_scale ** 2
        cands = [int(k) for k in np.argsort(-ratio) if s2 / 1.6 < ratio[k] < s2 * 1.6]
        if not cands:
            reasons.append(f"no marker square among {len(pts)} {'light' if light else 'dark'} blobs")
            continue
        sel = (ratio > 0.5) & (ratio < s2 * 1.6)
        idx = np.flatnonzero(sel)
        sub = pts[idx]
        for mirrored in (False, True):
            for cand in cands[:3]:
                if cand not in idx:
                    continue
                order = _grow_grid(sub, int(np.flatnonzero(idx == cand)[0]), spec, mirrored)
                if order is None:
                    continue
                if mirrored:
                    return TargetDetection(None, "the grid appears mirrored: turn off the camera's mirror/flip setting")
                return TargetDetection(sub[order], "", "light" if light else "dark", areas[idx][order])
        reasons.append(f"{'light' if light else 'dark'} blobs do not form the {spec.cols}x{spec.rows} grid")
    return TargetDetection(None, "target not found (" + "; ".join(reasons) + "): whole target in view, lit, in focus?")
