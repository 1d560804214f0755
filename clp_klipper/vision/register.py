"""Outline registration: align the layer's projected outline to the photo before segmenting.

The camera model (calibration + capture pose) puts the G-code outline where the part should
appear; a slipping mount, backlash, a skipped step or a rough scale puts it 0.2-1 mm off, and
the offset band along every wall then reads as defects. Registration finds the small
similarity (shift, turn, scale, in the image about the outline's centre) that puts the
outline on the part's own edges, within a bounded search:

* score: the mean edge strength across the outline, |n . grad I| summed over the colour
  channels (a green part on a blue bed has little gray contrast), sampled at points along
  every loop (outer walls and holes alike), each point's contribution capped so no single
  feature — a real hole at a corner, a glint — can pull the fit;
* search: translation on a grid over +-search_mm at a coarse scale (~6 px/mm), then a pattern
  search over shift, angle (+-search_deg) and scale (+-search_scale) at ~15 px/mm, down to
  0.02 mm steps;
* fit quality: the best score over the mean score with the outline displaced by 0.5 mm (at
  least 5 px) in 8 directions (a sharp peak = the outline sits on real edges). A fit below `min_fit` is
  "poor": the correction is not applied and detection is refused ("not judged: ..."), so
  misregistration is never counted as defects.

`coarse_fit` is the silhouette fit for a photo whose scale and pose are only roughly known (a
phone photo of a first layer): a search over scale, rotation and position maximising the
colour contrast between the filled outline and a band around it.

Pure: arrays in, data out.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from ..gcode.model import Loop
from . import order
from .camera import CameraModel, Pose


FIT_MIN_PX = 5.0     # the fit's displacement is at least this many pixels (see register_contours)
BLIND_LEVEL = 0.1    # a sample on "no edge": under this fraction of the outline's strong edges (90th percentile)


@dataclass
class RegisterSettings:
    search_mm: float = 1.5        # largest shift searched (mm, each axis)
    search_deg: float = 3.0       # largest turn searched (degrees)
    search_scale: float = 0.03    # largest scale change searched (fraction; a change must earn 1 % more score)
    min_fit: float = 1.25         # peak sharpness below this = poor fit (not applied, not judged)
    max_blind_mm: float = 3.0     # a longer stretch of the outline on no edge = poor fit (0 = off)
    spacing_mm: float = 0.25      # outline sample spacing (mm)
    edge_mm: float | None = None  # the visible edge (a bead's steepest flank) lies this far outside the loop (None: 0.42 x nozzle)
    colour: bool | None = None    # score colour edges (None: when the photo's channels differ)
    max_points: int = 320         # at most this many outline samples

    def __post_init__(self):
        if not 0 < self.search_mm <= 10 or not 0 <= self.search_deg <= 30 or not 0 <= self.search_scale <= 0.3:
            raise ValueError("search_mm must be 0..10, search_deg 0..30, search_scale 0..0.3")
        if not 1.0 <= self.min_fit <= 5:
            raise ValueError("min_fit must be 1..5")
        if not 0 <= self.max_blind_mm <= 100:
            raise ValueError("max_blind_mm must be 0..100 (0 = off)")


@dataclass
class Registration:
    dx_px: float
    dy_px: float
    deg: float                    # image-plane turn (degrees, counter-clockwise on screen = negative y-down angle)
    scale: float
    centre_px: tuple[float, float]
    fit: float                    # peak sharpness (best score / mean score 0.5 mm off)
    ok: bool
    dx_mm: float = 0.0            # the same correction in the bed frame (mm, on the layer plane)
    dy_mm: float = 0.0
    bed_deg: float = 0.0
    elapsed_ms: float = 0.0
    note: str = ""
    blind_mm: float = 0.0         # the longest stretch of the registered outline on no edge (mm)

    @property
    def shift_mm(self) -> float:
        return math.hypot(self.dx_mm, self.dy_mm)

    def to_dict(self) -> dict:
        return {"dx_mm": round(self.dx_mm, 3), "dy_mm": round(self.dy_mm, 3), "deg": round(self.bed_deg, 3),
                "scale": round(self.scale, 4), "shift_mm": round(self.shift_mm, 3), "fit": round(self.fit, 3),
                "ok": self.ok, "dx_px": round(self.dx_px, 2), "dy_px": round(self.dy_px, 2),
                "elapsed_ms": round(self.elapsed_ms, 2), "blind_mm": round(self.blind_mm, 2),
                **({"note": self.note} if self.note else {})}

    def matrix(self) -> np.ndarray:
        """2x3 pixel-space similarity: p' = s R (p - c) + c + t."""
        a = math.radians(self.deg)
        R = self.scale * np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        c = np.asarray(self.centre_px, float)
        t = c + (self.dx_px, self.dy_px) - R @ c
        return np.column_stack([R, t])

    def apply_px(self, pts: np.ndarray) -> np.ndarray:
        M = self.matrix()
        p = np.asarray(pts, float).reshape(-1, 2)
        return p @ M[:, :2].T + M[:, 2]

    def invert_px(self, pts: np.ndarray) -> np.ndarray:
        M = self.matrix()
        p = np.asarray(pts, float).reshape(-1, 2)
        return (p - M[:, 2]) @ np.linalg.inv(M[:, :2]).T


# ---- outline samples ------------------------------------------------------
def _samples(contours_px: Sequence[np.ndarray], step_px: float, max_points: int) -> tuple[np.ndarray, np.ndarray, list]:
    """Points along every closed contour, evenly by arc length (`step_px` apart, at most
    `max_points` in all), the unit normals there, and per contour (its sample count, their spacing px)."""
    polys, lens = [], []
    for c in contours_px:
        c = np.asarray(c, float)
        if len(c) < 3 or not np.isfinite(c).all():
            continue
        c = np.vstack([c, c[:1]])
        d = np.hypot(*np.diff(c, axis=0).T)
        polys.append((c, np.concatenate([[0.0], d.cumsum()])))
        lens.append(float(d.sum()))
    total = sum(lens)
    if total <= 0:
        return np.zeros((0, 2)), np.zeros((0, 2)), []
    step = max(step_px, total / max_points)
    # Each contour's sample positions and segments, then every sample's point and normal in one
    # pass over all contours (the same numbers as contour by contour).
    Cs, CUMs, Ts, Ks, base, parts = [], [], [], [], 0, []
    for c, cum in polys:
        n = int(cum[-1] // step)
        if n >= 1:
            parts.append((n, float(cum[-1] / n)))
            t = (np.arange(n) + 0.5) * (cum[-1] / n)
            Ts.append(t)
            Ks.append((np.searchsorted(cum, t, side="right") - 1).clip(0, len(c) - 2) + base)
            Cs.append(c)
            CUMs.append(cum)
            base += len(c)
    if not Ts:
        return np.zeros((0, 2)), np.zeros((0, 2)), []
    c, cum, t, k = np.concatenate(Cs), np.concatenate(CUMs), np.concatenate(Ts), np.concatenate(Ks)
    seg = c[k + 1] - c[k]
    L = np.maximum(np.hypot(seg[:, 0], seg[:, 1]), 1e-9)
    u = ((t - cum[k]) / L)[:, None]
    return c[k] + u * seg, np.column_stack([-seg[:, 1] / L, seg[:, 0] / L]), parts


def _longest_blind(weak: np.ndarray, parts: list) -> float:
    """The longest stretch (px of arc) of consecutive weak samples along any one closed contour."""
    best, i = 0.0, 0
    for n, spacing in parts:
        w = weak[i:i + n]
        i += n
        if not w.any():
            continue
        if w.all():
            return float(n * spacing)
        # runs on the loop: start just after a strong sample so a run across the contour's
        # start is counted whole
        edges = np.diff(np.concatenate([[0], np.roll(w, -(int(np.argmin(w)) + 1)).view(np.int8), [0]]))
        top = int((np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)).max())
        best = max(best, top * spacing)
    return best


def _grad(img: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel gradients (H, W[, C]) float32 of the smoothed image."""
    f = np.ascontiguousarray(img, dtype=np.float32)
    if sigma > 0.3:
        f = cv2.GaussianBlur(f, (0, 0), sigma)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    return gx, gy


def _bilinear(a: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """a (H, W, C) float32 sampled at float pixel coords -> (N, C) (cv2.remap; outside = 0)."""
    return _bilinear2(a, None, x, y)[0]


def _bilinear2(a: np.ndarray, b: np.ndarray | None, x: np.ndarray, y: np.ndarray) -> tuple:
    """_bilinear of `a` and of `b` (when given) at the same points: the maps are built once."""
    n = len(x)
    w = 4096                                   # remap wants rows and columns < 32767
    if n <= w:                                 # one row: no padding (remap treats each point alike)
        mx, my = np.asarray(x, np.float32).reshape(1, n), np.asarray(y, np.float32).reshape(1, n)
        rows, w = 1, n
    else:
        rows = -(-n // w)
        mx = np.zeros(rows * w, np.float32)
        my = np.zeros(rows * w, np.float32)
        mx[:n], my[:n] = x, y
        mx, my = mx.reshape(rows, w), my.reshape(rows, w)
    return tuple(cv2.remap(g, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0).reshape(rows * w, -1)[:n]
                 for g in ((a,) if b is None else (a, b)))


def _colourful(bgr: np.ndarray) -> bool:
    """Do the channels carry contrast the gray image does not (a green part on a blue bed)?"""
    h, w = bgr.shape[:2]
    small = cv2.resize(bgr, (max(1, w // 12), max(1, h // 12)), interpolation=cv2.INTER_NEAREST).reshape(-1, 3).astype(np.float32)
    gray = small @ np.array([0.114, 0.587, 0.299], np.float32)
    spread = float(np.abs(small - gray[:, None]).mean())
    return spread > 0.25 * max(float(gray.std()), 1.0)


class _Scorer:
    """Mean capped edge strength across the outline for a pixel-space similarity."""

    def __init__(self, img: np.ndarray, P: np.ndarray, N: np.ndarray, c: np.ndarray, f: float, sigma: float,
                 prescaled: bool = False):
        self.f = f
        small = img if prescaled or f <= 1 else cv2.resize(img, None, fx=1 / f, fy=1 / f, interpolation=cv2.INTER_AREA)
        self.gx, self.gy = _grad(small, sigma)
        # A box average over f x f puts small pixel i at full-resolution (f i + (f - 1) / 2).
        self.o = o = (f - 1) / 2.0 if f > 1 else 0.0
        self.P, self.N, self.c = (P - o) / f, N, (c - o) / f
        # score_many's operands, laid out once (the same numbers as slicing them on every call)
        d = self.P - self.c
        self._d0, self._d1 = np.ascontiguousarray(d[:, 0]), np.ascontiguousarray(d[:, 1])
        self._n0, self._n1 = np.ascontiguousarray(N[:, 0]), np.ascontiguousarray(N[:, 1])
        self._one = self.gx.ndim == 2          # one channel: no sum over channels
        e = self._edge(self.P, self.N)
        self.cap = max(float(np.partition(e, int(0.9 * (len(e) - 1)))[int(0.9 * (len(e) - 1))]) if len(e) else 1.0, 1e-3)

    def _edge(self, P, N):
        gx, gy = _bilinear2(self.gx, self.gy, P[:, 0], P[:, 1])
        return np.abs(gx * N[:, :1] + gy * N[:, 1:]).sum(axis=1)

    def _edges(self, Ps: Sequence[np.ndarray], N) -> list[np.ndarray]:
        """_edge at several point sets with the same normals, sampled in one pass."""
        P = np.concatenate(Ps)
        gx, gy = _bilinear2(self.gx, self.gy, P[:, 0], P[:, 1])
        n = len(N)
        return [np.abs(gx[k * n:(k + 1) * n] * N[:, :1] + gy[k * n:(k + 1) * n] * N[:, 1:]).sum(axis=1) for k in range(len(Ps))]

    def score(self, dx: float, dy: float, deg: float = 0.0, s: float = 1.0) -> float:
        """dx, dy in full-resolution px."""
        e, _ = self.strengths((dx, dy, deg, s))
        return float(np.minimum(e, self.cap).mean())

    def positions(self, cand: Sequence[float]) -> np.ndarray:
        """The samples at one (dx, dy, deg, s), in this level's pixels."""
        dx, dy, deg, sc = cand
        a = math.radians(deg)
        R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        return (self.P - self.c) @ (sc * R).T + self.c + (dx / self.f, dy / self.f)

    def strengths(self, cand: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """Per sample at one (dx, dy, deg, s): its edge strength (uncapped), and whether it lies
        inside this level's image."""
        a = math.radians(cand[2])
        R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        P = self.positions(cand)
        h, w = self.gx.shape[:2]
        inside = (P[:, 0] >= 1) & (P[:, 1] >= 1) & (P[:, 0] <= w - 2) & (P[:, 1] <= h - 2)
        return self._edge(P, self.N @ R.T), inside

    def score_many(self, cands: Sequence[Sequence[float]]) -> np.ndarray:
        """Scores of several (dx, dy, deg, s) at once (one remap, no Python loop over points)."""
        C = np.asarray(cands, np.float64).reshape(-1, 4)
        a = np.radians(C[:, 2])
        ca, sa = np.cos(a)[:, None], np.sin(a)[:, None]
        d0, d1, n0, n1 = self._d0, self._d1, self._n0, self._n1
        sc = C[:, 3:4]
        px = sc * (ca * d0 - sa * d1) + self.c[0] + C[:, 0:1] / self.f
        py = sc * (sa * d0 + ca * d1) + self.c[1] + C[:, 1:2] / self.f
        nx = ca * n0 - sa * n1
        ny = sa * n0 + ca * n1
        gx, gy = _bilinear2(self.gx, self.gy, px.ravel(), py.ravel())
        if self._one:
            e = np.abs(gx.reshape(nx.shape) * nx + gy.reshape(ny.shape) * ny)
        else:
            k, n = nx.shape
            e = np.abs(gx.reshape(k, n, -1) * nx[:, :, None] + gy.reshape(k, n, -1) * ny[:, :, None]).sum(axis=2)
        return np.minimum(e, self.cap, out=e).mean(axis=1)

    def score_grid(self, dxs: np.ndarray, dys: np.ndarray, deg: float = 0.0) -> np.ndarray:
        """Scores at every (dx, dy) of the grid at one turn, unit scale (one vectorised pass)."""
        return self.score_grids(dxs, dys, [deg])[0]

    def score_grids(self, dxs: np.ndarray, dys: np.ndarray, degs: Sequence[float]) -> list[np.ndarray]:
        """score_grid at each turn of `degs`, all sampled in one pass (the same numbers)."""
        X, Y = np.meshgrid(dxs / self.f, dys / self.f)
        N0s, pxs, pys = [], [], []
        for deg in degs:
            a = math.radians(deg)
            R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
            P0, N0 = (self.P - self.c) @ R.T + self.c, self.N @ R.T
            N0s.append(N0)
            pxs.append((P0[:, 0][None, :] + X.ravel()[:, None]).ravel())
            pys.append((P0[:, 1][None, :] + Y.ravel()[:, None]).ravel())
        px, py = np.concatenate(pxs), np.concatenate(pys)
        gx, gy = (g.reshape(len(N0s), X.size, len(self.P), -1) for g in _bilinear2(self.gx, self.gy, px, py))
        N0 = np.stack(N0s)[:, None]                        # (turns, 1, points, 2)
        if self._one:                                      # every turn in one pass (each number as before)
            e = np.abs(gx[..., 0] * N0[..., 0] + gy[..., 0] * N0[..., 1])
        else:
            e = np.abs(gx * N0[..., :1] + gy * N0[..., 1:]).sum(axis=3)
        m = np.minimum(e, self.cap, out=e).mean(axis=2)
        return [m[k].reshape(X.shape) for k in range(len(N0s))]


def register_contours(image: np.ndarray, contours_px: Sequence[np.ndarray], px_per_mm: float,
                      settings: RegisterSettings | None = None, edge_px: float = 0.0,
                      ignore: np.ndarray | None = None) -> Registration:
    """The pixel-space similarity that best puts `contours_px` (full-frame px) on the photo's edges.
    `edge_px`: the visible edge lies this far from the contour, away from the material (a
    G-code loop is a line's centre: its edge is half a line width out). `ignore`: a full-frame
    mask (> 0 = not print: drawings, a clip); outline samples on it count as unseen in the blind
    stretch test."""
    import time

    t0 = time.perf_counter()
    s = settings or RegisterSettings()
    H, W = image.shape[:2]
    pad = int(math.ceil((s.search_mm + 1.0) * px_per_mm))
    allp = np.concatenate([np.asarray(c, float) for c in contours_px if len(c)]) if contours_px else np.zeros((0, 2))
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    if len(allp) < 3:
        return Registration(0, 0, 0, 1, (0, 0), 0.0, False, note="no outline in view")
    x0 = int(max(0, np.floor(allp[:, 0].min()) - pad))
    y0 = int(max(0, np.floor(allp[:, 1].min()) - pad))
    x1 = int(min(W, np.ceil(allp[:, 0].max()) + pad + 1))
    y1 = int(min(H, np.ceil(allp[:, 1].max()) + pad + 1))
    if x1 - x0 < 8 or y1 - y0 < 8:
        return Registration(0, 0, 0, 1, (0, 0), 0.0, False, note="outline outside the frame")
    crop = image[y0:y1, x0:x1]
    colour = s.colour
    if colour is None:
        colour = crop.ndim == 3 and _colourful(crop)
    # The fine level is ~10 px/mm: shrink first (a box average over ff x ff, cheap at an
    # integer factor), then go to gray, so the full-resolution crop is read once.
    ff = max(1, int(px_per_mm // 10.0))
    if ff > 1:
        # a whole number of ff x ff cells: else the resize's ratio is not ff and the levels drift apart
        crop = crop[: crop.shape[0] // ff * ff, : crop.shape[1] // ff * ff]
        crop = cv2.resize(crop, (crop.shape[1] // ff, crop.shape[0] // ff), interpolation=cv2.INTER_AREA)
    if crop.ndim == 3 and not colour:
        crop = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY)
    local = [np.asarray(c, float) - (x0, y0) for c in contours_px]
    P, N, parts = _samples(local, max(1.0, s.spacing_mm * px_per_mm), s.max_points)
    if len(P) >= 8 and edge_px > 0:
        from .segment import xor_fill

        q = max(1.0, min(4.0, edge_px / 1.5))          # the material's side, on a coarser raster
        mat = xor_fill([c / q for c in local], (0, 0, int((x1 - x0) / q) + 1, int((y1 - y0) / q) + 1))
        probe = np.round((P + N * max(1.5 * q, edge_px)) / q).astype(int)
        inside = np.zeros(len(P), bool)
        okp = (probe[:, 0] >= 0) & (probe[:, 1] >= 0) & (probe[:, 0] < mat.shape[1]) & (probe[:, 1] < mat.shape[0])
        inside[okp] = mat[probe[okp, 1], probe[okp, 0]] > 0
        P = P + np.where(inside, -1.0, 1.0)[:, None] * N * edge_px    # step away from the material
    if len(P) < 8:
        return Registration(0, 0, 0, 1, (0, 0), 0.0, False, note="outline too small to register")
    c = (allp.min(axis=0) + allp.max(axis=0)) / 2 - (x0, y0)
    # One integer-factor pyramid: fine at ~10 px/mm, coarse at ~5 px/mm (INTER_AREA at an
    # integer factor is a plain box average, the fast path).
    fine_img = crop
    fc2 = max(1, int((px_per_mm / ff) // 5.0))
    coarse_img = cv2.resize(fine_img[: fine_img.shape[0] // fc2 * fc2, : fine_img.shape[1] // fc2 * fc2],
                            (fine_img.shape[1] // fc2, fine_img.shape[0] // fc2), interpolation=cv2.INTER_AREA) if fc2 > 1 else fine_img
    fc = ff * fc2
    # Coarse: translation grid 0.5 mm apart, smoothed over ~0.4 mm (a wide basin).
    sub = max(1, len(P) // 120)
    coarse = _Scorer(coarse_img, P[::sub], N[::sub], c, fc, 0.4 * px_per_mm / fc, prescaled=True)
    step = 0.5 * px_per_mm
    n = int(round(s.search_mm * px_per_mm / step))
    grid = np.arange(-n, n + 1) * step
    na = int(math.floor(s.search_deg / 1.5))
    angles = np.arange(-na, na + 1) * 1.5
    best, top = [0.0, 0.0, 0.0, 1.0], -1.0
    for a, sc in zip(angles, coarse.score_grids(grid, grid, [float(a) for a in angles])):
        # translation grid every 1.5 degrees (a turn moves the ends a lot)
        iy, ix = np.unravel_index(int(np.argmax(sc)), sc.shape)
        if sc[iy, ix] > top * (1.0 + (0.02 if a else 0.0)) or (a and top < 0):
            best, top = [float(grid[ix]), float(grid[iy]), float(a), 1.0], float(sc[iy, ix])
    # Fine: pattern search over shift, turn and scale.
    fine = _Scorer(fine_img, P, N, c, ff, max(0.6, 0.08 * px_per_mm / ff), prescaled=True)
    lim = [s.search_mm * px_per_mm, s.search_mm * px_per_mm, s.search_deg, s.search_scale]
    steps = [0.25 * px_per_mm, 0.25 * px_per_mm, 1.0 if s.search_deg else 0.0, 0.01 if s.search_scale else 0.0]
    cur = float(fine.score_many([best])[0])
    for _ in range(40):
        cands = []
        for k in range(4):
            if steps[k] <= 0:
                continue
            for sgn in (1, -1):
                cand = list(best)
                cand[k] += sgn * steps[k]
                if abs(cand[k] - (1.0 if k == 3 else 0.0)) <= lim[k] + 1e-9:
                    cands.append(cand)
        v = fine.score_many(cands) if cands else np.zeros(0)
        # Prefer the calibrated scale: a scale change must earn 1 % more score than it would otherwise.
        need = np.array([cur * (1.01 if abs(c_[3] - 1.0) > abs(best[3] - 1.0) + 1e-12 else 1.0) + 1e-9 for c_ in cands])
        if len(v) and np.any(v > need):
            k = int(np.argmax(np.where(v > need, v, -np.inf)))
            best, cur = cands[k], float(v[k])
            continue
        steps = [st / 2 for st in steps]
        if steps[0] < 0.02 * px_per_mm:
            break
    best, cur = _refine_on_edges(fine, best, cur, bool(s.search_deg), 0.1 * px_per_mm, lim)
    if abs(best[3] - 1.0) >= 0.005:
        # The rule above holds step by step; the scale left at the end must earn its 1 % too
        # (on a flat, capped score the search can leave the scale a step off, 0.1 mm at the ends;
        # under 0.5 % it is under 0.04 mm over a 15 mm half-length, not worth a second refinement).
        one = [best[0], best[1], best[2], 1.0]
        one_v = float(fine.score_many([one])[0])
        one, one_v = _refine_on_edges(fine, one, one_v, bool(s.search_deg), 0.1 * px_per_mm, lim)
        if one_v * 1.01 >= cur:
            best, cur = one, one_v
    # Fit: the peak over the outline displaced by 0.5 mm in 8 directions, and never by less than
    # FIT_MIN_PX: at a phone photo's few px/mm, 0.5 mm is within an edge's own spread (optics,
    # demosaicing, JPEG's 2 px chroma), so the score has not fallen there yet even on the right pose.
    d = max(0.5 * px_per_mm, FIT_MIN_PX)
    off = fine.score_many([(best[0] + d * math.cos(a), best[1] + d * math.sin(a), best[2], best[3])
                           for a in np.arange(8) * math.pi / 4])
    fit = cur / max(float(np.mean(off)), 1e-6)
    # Blind stretches: an outline that sits on the part's edges sits on them all along; one that
    # locked onto a neighbouring wall (a pose error beyond the search: a chamber's period) or lies
    # beside the part has stretches on nothing, while its other edges can make the peak as sharp
    # as the right pose's. Weak = under a tenth of the outline's own strong edges (its 90th
    # percentile); samples outside the photo are not weak, only unseen.
    e, inside = fine.strengths(best)
    if ignore is not None and ignore.shape[:2] == image.shape[:2]:
        q = fine.positions(best) * fine.f + fine.o + (x0, y0)          # this level's px -> the frame's
        qi = np.round(q).astype(int)
        ok_ = (qi[:, 0] >= 0) & (qi[:, 1] >= 0) & (qi[:, 0] < W) & (qi[:, 1] < H)
        hidden = np.zeros(len(qi), bool)
        hidden[ok_] = ignore[qi[ok_, 1], qi[ok_, 0]] > 0
        inside &= ~hidden
    weak = (e < BLIND_LEVEL * max(float(np.percentile(e, 90)), 1e-6)) & inside
    blind = _longest_blind(weak, parts) / px_per_mm
    ok = fit >= s.min_fit and (s.max_blind_mm <= 0 or blind <= s.max_blind_mm)
    reg = Registration(best[0], best[1], best[2], best[3], (float(c[0] + x0), float(c[1] + y0)), float(fit),
                       bool(ok), blind_mm=float(blind))
    if fit < s.min_fit:
        reg.note = f"the outline does not fit the photo's edges (fit {fit:.2f} < {s.min_fit:g})"
    elif not ok:
        reg.note = (f"{blind:.1f} mm of the outline lie on no edge (more than {s.max_blind_mm:g} mm): it sits beside "
                    "the part or on a neighbouring wall (a pose error beyond the search?)")
    reg.elapsed_ms = (time.perf_counter() - t0) * 1e3
    return reg


def _refine_on_edges(fine: "_Scorer", best: list, cur: float, turn: bool, max_px: float, lim: Sequence[float],
                     rounds: int = 3) -> tuple[list, float]:
    """Sub-step refinement (Gauss-Newton on edge points): where each outline sample's edge
    peaks along its normal (a parabola through |n . grad I| at -1, 0, +1 px of the fine
    level), then the shift (and turn) that best moves the samples onto those peaks, in least
    squares with the far-off ones trimmed. The capped score is flat on top once every sample
    sits on its edge, so the pattern search alone stops anywhere on that plateau (+-0.03 mm).
    Kept only if it stays a sub-step move (<= 0.1 mm, 0.6 deg) inside the search bounds and the
    capped score does not drop (a hole at a corner never pulls the fit)."""
    d0 = fine.P - fine.c
    out = list(best)
    H = 1.0                 # fine-level px either side of the sample
    for _ in range(rounds):
        a = math.radians(out[2])
        ca, sa = math.cos(a), math.sin(a)
        R = np.array([[ca, -sa], [sa, ca]])
        P = d0 @ (out[3] * R).T + fine.c + (out[0] / fine.f, out[1] / fine.f)
        N = fine.N @ R.T
        e = fine._edges([P + t * N for t in (-H, 0.0, H)], N)
        den = e[0] - 2 * e[1] + e[2]
        ok = (den < 0) & (e[1] >= 0.3 * fine.cap)
        delta = np.where(ok, 0.5 * H * (e[0] - e[2]) / np.where(ok, den, -1.0), 0.0)
        ok &= np.abs(delta) <= 2 * H
        if int(ok.sum()) < 12:
            break
        v = P - fine.c
        cols = [N[:, 0], N[:, 1]] + ([N[:, 0] * -v[:, 1] + N[:, 1] * v[:, 0]] if turn else [])
        A = np.column_stack(cols)[ok]
        b = delta[ok]
        x = np.linalg.lstsq(A, b, rcond=None)[0]
        r = A @ x - b
        keep = np.abs(r) <= max(2.5 * float(order.median(np.abs(r))) / 0.6745, 0.05)   # trim the far-off samples
        if int(keep.sum()) >= 12:
            x = np.linalg.lstsq(A[keep], b[keep], rcond=None)[0]
        out[0] += float(x[0]) * fine.f
        out[1] += float(x[1]) * fine.f
        if turn:
            out[2] += math.degrees(float(x[2]))
        if math.hypot(x[0], x[1]) < 0.02:
            break
    if math.hypot(out[0] - best[0], out[1] - best[1]) > max_px or abs(out[2] - best[2]) > 0.6 \
            or any(abs(out[k]) > lim[k] + 1e-9 for k in range(3)):
        return best, cur        # not a sub-step correction: the search's optimum stands
    v = float(fine.score_many([out])[0])
    if v < cur * 0.995:
        return best, cur
    return out, v


def register(image: np.ndarray, loops: Sequence[Loop], z: float, camera: CameraModel, pose: Pose,
             settings: RegisterSettings | None = None, nozzle_mm: float = 0.4, *,
             contours: Sequence[np.ndarray] | None = None, px_per_mm: float | None = None,
             ignore: np.ndarray | None = None) -> Registration:
    """Register the layer's loops (bed mm at height z) to `image` taken at `pose`; fills the
    bed-frame correction (dx_mm, dy_mm, bed_deg). `contours`, `px_per_mm`: the loops' projection
    and scale when the caller has them already (segment() of the same loops, nothing excluded).
    `ignore`: full-frame mask of pixels known not to be print (detect's): unseen, not edgeless."""
    from .segment import ppm_at_layer, outer_loops, project_loops

    if contours is None or px_per_mm is None:
        use = outer_loops(loops)
        contours = project_loops(use, z, camera, pose)
        ppm = ppm_at_layer(use, z, camera, pose)
    else:
        ppm = px_per_mm
    s = settings or RegisterSettings()
    edge_mm = s.edge_mm if s.edge_mm is not None else 0.42 * nozzle_mm
    reg = register_contours(image, contours, ppm, s, edge_px=edge_mm * ppm, ignore=ignore)
    if reg.centre_px != (0, 0):
        c = np.asarray(reg.centre_px, float)
        px = np.array([c, c + (10.0, 0.0)])
        bed0 = camera.pixel_to_bed(px, pose, z)
        bed1 = camera.pixel_to_bed(reg.apply_px(px), pose, z)
        reg.dx_mm, reg.dy_mm = (float(v) for v in bed1[0] - bed0[0])
        a0 = math.atan2(*(bed0[1] - bed0[0])[::-1])
        a1 = math.atan2(*(bed1[1] - bed1[0])[::-1])
        reg.bed_deg = float(math.degrees((a1 - a0 + math.pi) % (2 * math.pi) - math.pi))
    return reg


def registered_loops(loops: Sequence[Loop], z: float, camera: CameraModel, pose: Pose, reg: Registration) -> list[Loop]:
    """The loops moved in the bed frame so that they project where the registration put them."""
    out = []
    for lp in loops:
        px = camera.project_xy(lp.points, z, pose)
        bed = camera.pixel_to_bed(reg.apply_px(px), pose, z)
        out.append(Loop(bed, lp.object, lp.source, lp.closed))
    return out


def to_gcode_frame(xy: np.ndarray, z: float, camera: CameraModel, pose: Pose, reg: Registration) -> np.ndarray:
    """Bed points seen through the registered outline -> the G-code frame (undo the correction)."""
    px = camera.project_xy(np.asarray(xy, float).reshape(-1, 2), z, pose)
    return camera.pixel_to_bed(reg.invert_px(px), pose, z)


# ---- coarse silhouette fit (a photo whose scale and pose are only roughly known) ----------
@dataclass
class Placement:
    """Where the layer lies in a photo: bed mm (x, y) -> pixel u = s R(deg) (x, -y) + (tx, ty)."""

    px_per_mm: float
    deg: float
    tx: float
    ty: float
    score: float
    elapsed_ms: float = 0.0

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        p = np.asarray(xy, float).reshape(-1, 2) * (1.0, -1.0)
        a = math.radians(self.deg)
        R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        return self.px_per_mm * p @ R.T + (self.tx, self.ty)

    def to_dict(self) -> dict:
        return {"px_per_mm": round(self.px_per_mm, 3), "deg": round(self.deg, 2), "tx_px": round(self.tx, 1),
                "ty_px": round(self.ty, 1), "score": round(self.score, 3), "elapsed_ms": round(self.elapsed_ms, 1)}


def _silhouette_scores(chans: list[np.ndarray], sq: list[np.ndarray], inner: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """Fisher contrast, summed over channels, between the template's inside and its ring at
    every placement (cv2.matchTemplate sums)."""
    ni, nr = float(inner.sum()) / 255.0, float(ring.sum()) / 255.0
    fi, fr = inner.astype(np.float32) / 255.0, ring.astype(np.float32) / 255.0
    out = None
    for c, c2 in zip(chans, sq):
        si = cv2.matchTemplate(c, fi, cv2.TM_CCORR)
        sr = cv2.matchTemplate(c, fr, cv2.TM_CCORR)
        qi = cv2.matchTemplate(c2, fi, cv2.TM_CCORR)
        qr = cv2.matchTemplate(c2, fr, cv2.TM_CCORR)
        mi, mr = si / ni, sr / nr
        vi, vr = np.maximum(qi / ni - mi * mi, 0), np.maximum(qr / nr - mr * mr, 0)
        g = float(c.var()) + 1.0
        # Contrast between the inside and the band, against the photo's own spread; an
        # inside (and band) that is uneven scores less.
        f = (mi - mr) ** 2 / (g + vi + vr)
        out = f if out is None else out + f
    return out


def _template(loops_mm: Sequence[np.ndarray], s: float, deg: float, ring_px: int):
    pl = Placement(s, deg, 0.0, 0.0, 0.0)
    polys = [pl.to_px(p) for p in loops_mm]
    allp = np.concatenate(polys)
    lo = allp.min(axis=0) - ring_px - 2
    polys = [p - lo for p in polys]
    w, h = (np.ceil(allp.max(axis=0) - allp.min(axis=0)) + 2 * ring_px + 5).astype(int)
    from .segment import xor_fill

    inner = xor_fill(polys, (0, 0, int(w), int(h)))
    solid = np.zeros_like(inner)
    cv2.fillPoly(solid, [np.round(p * 16).astype(np.int32).reshape(-1, 1, 2) for p in polys], 255, cv2.LINE_8, shift=4)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * ring_px + 1, 2 * ring_px + 1))
    ring = cv2.subtract(cv2.dilate(solid, k), solid)
    return inner, ring, lo


def coarse_fit(image: np.ndarray, loops: Sequence[Loop], px_per_mm: float | None = None, *,
               scale_range: float = 0.3, deg_step: float = 15.0, work_px: int = 320) -> Placement:
    """Find the layer's silhouette in a photo: scale (px/mm; within +-`scale_range` of
    `px_per_mm` when given, else any size from 12 % to 90 % of the photo), rotation (all
    round, `deg_step` apart, then refined) and position maximising the colour contrast between
    the filled outline and a band around it. Two passes: the whole search on a photo shrunk to
    0.8 x `work_px`, then around the best at `work_px`."""
    import time

    t0 = time.perf_counter()
    H, W = image.shape[:2]
    polys = [np.asarray(lp.points, float) for lp in loops if len(lp.points) >= 3]
    if not polys:
        raise ValueError("no outline to fit")
    allp = np.concatenate(polys)
    size_mm = float(max(np.ptp(allp[:, 0]), np.ptp(allp[:, 1]), 1e-3))

    def pyramid(px):
        d = max(1.0, max(W, H) / px)
        small = cv2.resize(image, (int(round(W / d)), int(round(H / d))), interpolation=cv2.INTER_AREA).astype(np.float32)
        if small.ndim == 2:
            small = small[:, :, None]
        chans = [np.ascontiguousarray(small[:, :, i]) for i in range(small.shape[2])]
        return d, chans, [c * c for c in chans]

    best = [-1.0, 0.0, 0.0, 0.0, 0.0]

    def search(level, scale_list, deg_list):
        d, chans, sq = level
        hs, ws = chans[0].shape
        for s in scale_list:
            sd = s / d
            ring = max(2, int(round(0.08 * size_mm * sd)))
            for deg in deg_list:
                inner, ringm, lo = _template(polys, sd, deg, ring)
                if inner.shape[0] >= hs or inner.shape[1] >= ws or not inner.any():
                    continue
                sc = _silhouette_scores(chans, sq, inner, ringm)
                iy, ix = np.unravel_index(int(np.argmax(sc)), sc.shape)
                if sc[iy, ix] > best[0]:
                    best[:] = [float(sc[iy, ix]), float(s), float(deg), float((ix - lo[0]) * d), float((iy - lo[1]) * d)]

    if px_per_mm:
        scales = px_per_mm * np.exp(np.linspace(-math.log(1 + scale_range), math.log(1 + scale_range), 9))
    else:
        lo_s, hi_s = 0.12 * min(W, H) / size_mm, 0.9 * min(W, H) / size_mm
        scales = np.exp(np.linspace(math.log(lo_s), math.log(hi_s), 18))
    search(pyramid(work_px * 0.8), scales, np.arange(0.0, 360.0, deg_step))
    if best[0] > 0:
        s0, a0 = best[1], best[2]
        best[0] = -1.0
        step = float(np.exp(np.diff(np.log(scales)).mean())) if len(scales) > 1 else 1.1
        search(pyramid(work_px), s0 * step ** np.linspace(-1, 1, 7), a0 + np.linspace(-deg_step, deg_step, 9))
    score, s, deg, tx, ty = best
    return Placement(s, deg, tx, ty, score, (time.perf_counter() - t0) * 1e3)
