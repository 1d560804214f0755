"""G2/G3 arc geometry, vectorised: centres (I/J or R form), sweeps, lengths, extremes, points."""
from __future__ import annotations

import numpy as np

TAU = 2.0 * np.pi
SEG_MM = 0.5        # linearisation: chord length at most this ...
SEG_DEG = 10.0      # ... and at most this many degrees per segment


def centres(x0, y0, x1, y1, i, j, r, cw) -> tuple[np.ndarray, np.ndarray]:
    """Centre of each arc. I/J (offsets from the start) win over R when both are given.

    R form (Marlin's rule): R > 0 takes the short way (<= 180 deg), R < 0 the long way.
    """
    i = np.nan_to_num(i)
    j = np.nan_to_num(j)
    cx, cy = x0 + i, y0 + j
    use_r = np.isfinite(r) & (i == 0) & (j == 0)
    if np.any(use_r):
        k = np.flatnonzero(use_r)
        dx, dy = x1[k] - x0[k], y1[k] - y0[k]
        d = np.hypot(dx, dy)
        rr = r[k]
        h = np.sqrt(np.maximum(rr * rr - 0.25 * d * d, 0.0))
        e = np.where(cw[k] ^ (rr < 0), -1.0, 1.0)
        dinv = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 0.0)
        cx[k] = 0.5 * (x0[k] + x1[k]) + e * h * (-dy * dinv)
        cy[k] = 0.5 * (y0[k] + y1[k]) + e * h * (dx * dinv)
    return cx, cy


def sweeps(x0, y0, x1, y1, cx, cy, cw, turns=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start angle, signed sweep (CCW > 0) and radius of each arc.

    An arc ending where it starts is a full circle (Orca's helical lift `G3 Z.. I.. J.. P1`).
    """
    a0 = np.arctan2(y0 - cy, x0 - cx)
    a1 = np.arctan2(y1 - cy, x1 - cx)
    rad = np.hypot(x0 - cx, y0 - cy)
    full = np.hypot(x1 - x0, y1 - y0) < 1e-9
    ccw = np.mod(a1 - a0, TAU)
    cwv = np.mod(a0 - a1, TAU)
    ccw = np.where(full | (ccw < 1e-12), TAU, ccw)
    cwv = np.where(full | (cwv < 1e-12), TAU, cwv)
    sw = np.where(cw, -cwv, ccw)
    if turns is not None:
        extra = np.nan_to_num(turns, nan=1.0)
        extra = np.maximum(extra, 1.0) - 1.0
        sw = sw + np.sign(sw) * TAU * extra
    return a0, sw, rad


def lengths(sw, rad, dz) -> np.ndarray:
    return np.hypot(np.abs(sw) * rad, dz)


def extremes(cx, cy, rad, a0, sw) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-arc bbox (xmin, ymin, xmax, ymax) including the axis-crossing points."""
    x0 = cx + rad * np.cos(a0)
    y0 = cy + rad * np.sin(a0)
    a1 = a0 + sw
    x1 = cx + rad * np.cos(a1)
    y1 = cy + rad * np.sin(a1)
    xmin, xmax = np.minimum(x0, x1), np.maximum(x0, x1)
    ymin, ymax = np.minimum(y0, y1), np.maximum(y0, y1)
    for th, attr in ((0.0, "xmax"), (0.5 * np.pi, "ymax"), (np.pi, "xmin"), (1.5 * np.pi, "ymin")):
        rel = np.where(sw >= 0, np.mod(th - a0, TAU), np.mod(a0 - th, TAU))
        hit = rel <= np.abs(sw)
        px, py = cx + rad * np.cos(th), cy + rad * np.sin(th)
        if attr == "xmax":
            xmax = np.where(hit, np.maximum(xmax, px), xmax)
        elif attr == "xmin":
            xmin = np.where(hit, np.minimum(xmin, px), xmin)
        elif attr == "ymax":
            ymax = np.where(hit, np.maximum(ymax, py), ymax)
        else:
            ymin = np.where(hit, np.minimum(ymin, py), ymin)
    return xmin, ymin, xmax, ymax


def segment_counts(sw, rad) -> np.ndarray:
    n_len = np.ceil(np.abs(sw) * rad / SEG_MM)
    n_ang = np.ceil(np.abs(sw) / np.radians(SEG_DEG))
    return np.maximum(np.maximum(n_len, n_ang), 1).astype(np.int64)


def points(cx, cy, rad, a0, sw, z0, z1, n) -> tuple[np.ndarray, np.ndarray]:
    """Points along each arc, start excluded, end included: (sum(n), 3) and the owner index."""
    owner = np.repeat(np.arange(len(n)), n)
    first = np.cumsum(n) - n
    step = (np.arange(int(n.sum())) - np.repeat(first, n) + 1) / np.repeat(n, n)
    ang = a0[owner] + sw[owner] * step
    px = cx[owner] + rad[owner] * np.cos(ang)
    py = cy[owner] + rad[owner] * np.sin(ang)
    pz = z0[owner] + (z1[owner] - z0[owner]) * step
    return np.column_stack([px, py, pz]), owner
