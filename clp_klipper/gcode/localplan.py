"""Local ironing's plan: which pieces of the layer's toolpath to re-run, grouped in patches,
in what order, and how to get from one to the next. Pure: coordinates in, a plan out.

* patches: the defect points whose discs (radius `margin`, or one per point) come within `merge_mm` of each
  other are one patch (single linkage), so nearly touching patches are ironed in one go; a
  point with an axis (a gap along a line: its half-length and direction) has a capsule, the
  points within the radius of that axis, instead of a disc;
* tour: the patches are visited in a short order, from where the nozzle is to where the
  layer ended (nearest neighbour, then 2-opt with both ends fixed); inside a patch the
  pieces are chained nearest-first, a straight piece run backwards when its far end is nearer,
  then 2-opt (a run of straight pieces reversed, each piece then running the other way),
  unless the slicer's own order inside the patch is shorter; and the whole plan is never
  longer than the pieces in the layer's own order (then that order is kept);
* travel: a travel that crosses a wall (an edge of the layer's loops, its ends excluded by
  `WALL_END_MM`) is a hop (retract, lift, travel, lower); any other travel stays at layer Z,
  retracted only when longer than `retract_min_mm`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

WALL_END_MM = 0.15        # a travel may start or end on a wall (pieces lie on the perimeters)
RETRACT_MIN_MM = 2.0      # travels shorter than this are not retracted (PrusaSlicer's retract_before_travel)

XY = tuple[float, float]


@dataclass
class Piece:
    """One straight (or arc) part of a printing move, to be re-run."""

    op: object                       # the layer's Op it lies on
    p0: tuple[float, float, float]
    p1: tuple[float, float, float]
    e: float                         # its share of the op's filament
    length: float
    point: int                       # the nearest defect point (index into points)
    reversible: bool = True          # straight pieces may run backwards; arcs keep their direction
    reversed: bool = False

    @property
    def start(self):
        return self.p1 if self.reversed else self.p0

    @property
    def end(self):
        return self.p0 if self.reversed else self.p1


@dataclass
class Plan:
    patches: list[list[int]]                       # defect point indices per patch, in tour order
    pieces: list[list[Piece]] = field(default_factory=list)   # per patch, in ironing order
    input_tour_mm: float = 0.0                     # travel of the pieces in the layer's order (for comparison)
    tour_mm: float = 0.0                           # travel of the planned order (between pieces, start and end included)


def axis_ends(point: XY, axis: XY | None) -> tuple[XY, XY]:
    """The ends of a patch's axis: the point itself (a disc), or point -/+ half-axis (a capsule)."""
    if not axis or (abs(axis[0]) < 1e-12 and abs(axis[1]) < 1e-12):
        return point, point
    return (point[0] - axis[0], point[1] - axis[1]), (point[0] + axis[0], point[1] + axis[1])


def dist_to_axis(p: XY, a: XY, b: XY) -> float:
    """Distance from `p` to the segment a-b (a point when a == b)."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    den = dx * dx + dy * dy
    t = 0.0 if den < 1e-18 else max(0.0, min(1.0, ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / den))
    return math.hypot(p[0] - a[0] - t * dx, p[1] - a[1] - t * dy)


def _cross(o: XY, a: XY, b: XY) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def axis_gap(a0: XY, a1: XY, b0: XY, b1: XY) -> float:
    """Distance between the segments a0-a1 and b0-b1 (0 when they cross)."""
    if a0 != a1 and b0 != b1:
        d1, d2 = _cross(b0, b1, a0), _cross(b0, b1, a1)
        d3, d4 = _cross(a0, a1, b0), _cross(a0, a1, b1)
        if d1 * d2 < 0 and d3 * d4 < 0:
            return 0.0
    return min(dist_to_axis(a0, b0, b1), dist_to_axis(a1, b0, b1), dist_to_axis(b0, a0, a1), dist_to_axis(b1, a0, a1))


def patches_of(points: Sequence[XY], margin, merge_mm: float, axes: Sequence[XY | None] | None = None) -> list[list[int]]:
    """Single-linkage groups of points whose discs (radius `margin`: one, or one per point) are
    within `merge_mm` of touching; with `axes` a point's patch is the capsule around its axis
    (point -/+ half-axis: a gap along a line) at that radius."""
    n = len(points)
    radii = [margin] * n if isinstance(margin, (int, float)) else list(margin)
    ends = [axis_ends(points[i], axes[i] if axes else None) for i in range(n)]
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            if axis_gap(*ends[i], *ends[j]) <= radii[i] + radii[j] + merge_mm:
                parent[find(i)] = find(j)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return list(groups.values())


def _path_len(order: Sequence[int], cents: Sequence[XY], start: XY | None, end: XY | None) -> float:
    pts = ([start] if start is not None else []) + [cents[k] for k in order] + ([end] if end is not None else [])
    return sum(math.dist(a, b) for a, b in zip(pts, pts[1:]))


def tour(cents: Sequence[XY], start: XY | None = None, end: XY | None = None, max_rounds: int = 50) -> list[int]:
    """A short open tour through `cents` from `start` to `end` (either may be None):
    nearest neighbour, improved by 2-opt (segment reversals) until no reversal shortens it."""
    n = len(cents)
    if n <= 1:
        return list(range(n))
    left = set(range(n))
    here = start if start is not None else cents[0]
    order: list[int] = []
    while left:
        k = min(left, key=lambda i: (math.dist(here, cents[i]), i))
        order.append(k)
        left.remove(k)
        here = cents[k]
    pts = lambda o: ([start] if start is not None else []) + [cents[k] for k in o] + ([end] if end is not None else [])  # noqa: E731
    off = 1 if start is not None else 0
    for _ in range(max_rounds):
        better = False
        p = pts(order)
        for i in range(len(order) - 1):
            for j in range(i + 1, len(order)):
                a, b = i + off, j + off          # reverse order[i..j]: edges (a-1, a) and (b, b+1) change
                before = (math.dist(p[a - 1], p[a]) if a - 1 >= 0 else 0.0) + (math.dist(p[b], p[b + 1]) if b + 1 < len(p) else 0.0)
                after = (math.dist(p[a - 1], p[b]) if a - 1 >= 0 else 0.0) + (math.dist(p[a], p[b + 1]) if b + 1 < len(p) else 0.0)
                if after < before - 1e-9:
                    order[i:j + 1] = order[i:j + 1][::-1]
                    p = pts(order)
                    better = True
        if not better:
            break
    return order


def chain(pieces: list[Piece], here: XY, improve: bool = True) -> list[Piece]:
    """The pieces of one patch, nearest first from `here`, each run the way that starts nearer,
    then improved by 2-opt."""
    start = here
    left = list(pieces)
    out: list[Piece] = []
    while left:
        best, best_d, rev = 0, math.inf, False
        for k, pc in enumerate(left):
            d0 = math.dist(here, pc.p0[:2])
            if d0 < best_d:
                best, best_d, rev = k, d0, False
            if pc.reversible:
                d1 = math.dist(here, pc.p1[:2])
                if d1 < best_d:
                    best, best_d, rev = k, d1, True
        pc = left.pop(best)
        pc.reversed = rev
        out.append(pc)
        here = pc.end[:2]
    return _two_opt_pieces(out, start) if improve else out


def _two_opt_pieces(seq: list[Piece], start: XY, max_rounds: int = 20) -> list[Piece]:
    """2-opt on a patch's chain: a run of reversible pieces reversed (each piece then runs
    the other way) when that shortens the travel into and out of it."""
    n = len(seq)
    if n < 3 or n > 150:         # O(n^2) per round: a patch of more pieces keeps its nearest-first chain
        return seq
    for _ in range(max_rounds):
        better = False
        for i in range(n - 1):
            if not seq[i].reversible:
                continue
            prev = seq[i - 1].end[:2] if i > 0 else start
            for j in range(i + 1, n):
                if not seq[j].reversible:
                    break                # runs of reversible pieces only (arcs keep their direction)
                a0, b1 = seq[i].start[:2], seq[j].end[:2]
                nxt = seq[j + 1].start[:2] if j + 1 < n else None
                before = math.dist(prev, a0) + (math.dist(b1, nxt) if nxt is not None else 0.0)
                after = math.dist(prev, b1) + (math.dist(a0, nxt) if nxt is not None else 0.0)
                if after < before - 1e-9:
                    seg = seq[i:j + 1][::-1]
                    for pc in seg:
                        pc.reversed = not pc.reversed
                    seq[i:j + 1] = seg
                    better = True
        if not better:
            break
    return seq


def travel_mm(seq: Sequence[Piece], start: XY | None, end: XY | None) -> float:
    here = start
    total = 0.0
    for pc in seq:
        if here is not None:
            total += math.dist(here, pc.start[:2])
        here = pc.end[:2]
    if end is not None and here is not None:
        total += math.dist(here, end)
    return total


def plan(pieces: list[Piece], points: Sequence[XY], margin, merge_mm: float,
         start: XY | None, end: XY | None, axes: Sequence[XY | None] | None = None) -> Plan:
    """Patches (merged), their tour and each patch's piece order."""
    input_mm = travel_mm(pieces, start, end)
    groups = [g for g in patches_of(points, margin, merge_mm, axes)]
    by_point = {}
    for gi, g in enumerate(groups):
        for i in g:
            by_point[i] = gi
    members: list[list[Piece]] = [[] for _ in groups]
    for pc in pieces:
        members[by_point[pc.point]].append(pc)
    keep = [gi for gi in range(len(groups)) if members[gi]]
    cents = []
    for gi in keep:
        pts = np.array([[*pc.p0[:2], *pc.p1[:2]] for pc in members[gi]], float).reshape(-1, 2)
        cents.append((float(pts[:, 0].mean()), float(pts[:, 1].mean())))
    order = tour(cents, start, end)
    out = Plan([groups[keep[k]] for k in order])
    here = start
    for k in order:
        mine = members[keep[k]]
        entry = here if here is not None else cents[k]
        seq = chain([_fresh(pc) for pc in mine], entry)
        own = [_fresh(pc) for pc in mine]          # the slicer's own order inside the patch
        if travel_mm(own, entry, None) < travel_mm(seq, entry, None):
            seq = own
        out.pieces.append(seq)
        here = seq[-1].end[:2]
    out.input_tour_mm = input_mm
    out.tour_mm = travel_mm([pc for seq in out.pieces for pc in seq], start, end)
    if out.tour_mm > input_mm:
        # never longer than the layer's own order (a slicer's order can beat the heuristics)
        firsts: list[int] = []
        for pc in pieces:
            g = by_point[pc.point]
            if g not in firsts:
                firsts.append(g)
        out = Plan([groups[g] for g in firsts], [[_fresh(pc) for pc in pieces]], input_mm, input_mm)
    return out


def _fresh(pc: Piece) -> Piece:
    return Piece(pc.op, pc.p0, pc.p1, pc.e, pc.length, pc.point, pc.reversible)


# ------------------------------------------------------------------ walls

def wall_edges(loops: Sequence[np.ndarray]) -> np.ndarray:
    """(M, 4) x0 y0 x1 y1: every edge of the layer's loops (closed)."""
    segs = [np.column_stack([p, np.roll(p, -1, axis=0)]) for p in (np.asarray(lp, float) for lp in loops) if len(p) >= 2]
    return np.vstack(segs) if segs else np.zeros((0, 4))


def crosses_wall(a: XY, b: XY, edges: np.ndarray, end_mm: float = WALL_END_MM) -> bool:
    """The travel a -> b crosses a wall edge (away from its own ends: a piece may start on a wall)."""
    if len(edges) == 0:
        return False
    d = math.dist(a, b)
    if d <= 2 * end_mm:
        return False
    t0, t1 = end_mm / d, 1.0 - end_mm / d
    ax, ay = a[0] + (b[0] - a[0]) * t0, a[1] + (b[1] - a[1]) * t0
    bx, by = a[0] + (b[0] - a[0]) * t1, a[1] + (b[1] - a[1]) * t1
    px, py, qx, qy = edges[:, 0], edges[:, 1], edges[:, 2], edges[:, 3]
    rx, ry = bx - ax, by - ay
    sx, sy = qx - px, qy - py
    den = rx * sy - ry * sx
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((px - ax) * sy - (py - ay) * sx) / den
        u = ((px - ax) * ry - (py - ay) * rx) / den
    hit = (np.abs(den) > 1e-12) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    return bool(hit.any())
