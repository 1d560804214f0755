"""Print-time estimate: trapezoidal moves with Klipper-style junction speeds, vectorised.

Model (docs/gcode.md, "The time model"):
- each move cruises at v = min(F/60, max velocity) and accelerates/decelerates at the
  acceleration in force for its kind (M204 P/S print, T travel, R retract; SET_VELOCITY_LIMIT
  ACCEL; capped by M201 X/Y), defaults below when the file sets none;
- the speed at a junction of two moves is Klipper's square-corner-velocity rule
  (junction deviation = scv^2 (sqrt 2 - 1) / a, plus the centripetal limit of both moves),
  capped by both cruise speeds; moves start and end at rest around E-only moves;
- one look-ahead step only (no full forward/backward planner pass): where a short move
  cannot reach its neighbours' junction speeds, its time is distance / mean speed;
- E-only moves (retract, prime) run at their F with the retract acceleration;
- G4 dwells add their time; heating waits (M109/M190) and firmware macros add nothing.
"""
from __future__ import annotations

import numpy as np

DEFAULT_ACCEL = 1500.0      # mm/s^2
DEFAULT_VMAX = 300.0        # mm/s
DEFAULT_SCV = 5.0           # mm/s (Klipper's default square_corner_velocity)
DEFAULT_F = 1500.0          # mm/min when a move comes before any F


def move_times(dx, dy, dz, dist, de, f, accel, vmax, scv, chord=None) -> np.ndarray:
    """Time (s) of each row. dist is the path length (arc length for arcs); f in mm/min.

    chord: sqrt(dx^2 + dy^2 + dz^2) when the caller has it (the direction of each move)."""
    n = len(dist)
    t = np.zeros(n)
    if n == 0:
        return t
    f = np.array(f, dtype=np.float64)
    f[~((f > 0) & (f < np.inf))] = DEFAULT_F      # NaN, <= 0 and inf
    v = np.minimum(f / 60.0, vmax)
    a = np.broadcast_to(np.maximum(accel, 1.0), (n,))
    xyz = dist > 1e-9
    eonly = ~xyz & (np.abs(de) > 1e-12)
    # E-only moves: from rest to rest along |de|
    if np.any(eonly):
        t[eonly] = _trapezoid(np.abs(de[eonly]), v[eonly], a[eonly], 0.0, 0.0)
    mv = np.flatnonzero(xyz)
    if len(mv) == 0:
        return t
    d = dist[mv]
    ch = np.sqrt(dx[mv] ** 2 + dy[mv] ** 2 + dz[mv] ** 2) if chord is None else chord[mv]
    inv = 1.0 / np.maximum(ch, 1e-12)
    ux, uy, uz = dx[mv] * inv, dy[mv] * inv, dz[mv] * inv
    vm, am = v[mv], a[mv]
    scalar_scv = np.ndim(scv) == 0
    scv = float(scv) if scalar_scv else np.broadcast_to(np.asarray(scv, dtype=float), (n,))[mv]
    # junction between consecutive motion rows (only when adjacent in the row table or
    # separated by rows without motion, e.g. F-only lines)
    m = len(mv)
    jv2 = np.zeros(m + 1)   # jv2[k] = speed^2 at the start of motion row k
    if m > 1:
        dot = ux[:-1] * ux[1:] + uy[:-1] * uy[1:]
        if uz.any():                  # planar moves add only zeros
            dot += uz[:-1] * uz[1:]
        cos_t = -dot
        cos_t = np.clip(cos_t, -0.999999, 0.999999)
        sin_h = np.sqrt(0.5 * (1.0 - cos_t))
        r_jd = sin_h / (1.0 - sin_h)
        tan_h = sin_h / np.sqrt(0.5 * (1.0 + cos_t))
        a2 = am[1:]
        s1 = scv if scalar_scv else scv[1:]
        jd = s1 * s1 * (np.sqrt(2.0) - 1.0) / a2
        v2 = np.minimum(r_jd * jd * a2, 0.5 * d[1:] * tan_h * a2)
        v2 = np.minimum(v2, 0.5 * d[:-1] * tan_h * am[:-1])
        v2 = np.minimum(v2, np.minimum(vm[:-1], vm[1:]) ** 2)
        # no junction across an E-only move or a gap of skipped rows that moved the extruder
        between = np.zeros(m - 1, bool)
        if np.any(eonly):
            ce = np.cumsum(eonly)
            between = ce[mv[1:]] - ce[mv[:-1]] > 0
        v2[between] = 0.0
        jv2[1:m] = v2
    v0 = np.sqrt(jv2[:-1])
    v1 = np.sqrt(jv2[1:])
    t[mv] = _trapezoid(d, vm, am, v0, v1)
    return t


def _trapezoid(d, v, a, v0, v1) -> np.ndarray:
    v0 = np.minimum(v0, v)
    v1 = np.minimum(v1, v)
    vv, v00, v11, a2 = v * v, v0 * v0, v1 * v1, 2 * a     # each used twice
    da = (vv - v00) / a2
    dd = (vv - v11) / a2
    cruise = da + dd <= d
    t_cruise = (v - v0) / a + (v - v1) / a + (d - da - dd) / v
    vp2 = (a2 * d + v00 + v11) / 2
    vp = np.sqrt(np.maximum(vp2, 0))
    feasible = vp >= np.maximum(v0, v1)
    t_peak = (vp - v0) / a + (vp - v1) / a
    out = t_cruise
    nc = np.flatnonzero(~cruise)
    if len(nc):
        t_mean = d[nc] / np.maximum(0.5 * (v0[nc] + v1[nc]), 1e-6)
        out[nc] = np.where(feasible[nc], t_peak[nc], t_mean)
    return out
