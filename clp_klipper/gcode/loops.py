"""External-perimeter loops: chain the marked rows into pieces, stitch the pieces shut per layer.

Slicers split one outer loop into several typed pieces (PrusaSlicer: External perimeter +
Overhang perimeter; Orca/Bambu: Outer wall + Overhang wall). Consecutive marked rows with
no motion in between form a piece; pieces whose ends meet (within ~1.5 line widths) are
joined; a chain whose end comes back to its start (within 2 line widths: the slicer's seam
gap) is closed. Overhang-only chains are internal perimeters (PrusaSlicer marks overhanging
inner perimeters the same way) unless they are closed and away from every outer chain.

Without feature markers the outer loops come from geometry: closed extrusion chains, the
outermost of each island (a skirt, detached from what it encloses, is skipped) and the
innermost around each hole (a loop enclosing no extrusion).
"""
from __future__ import annotations

import math

import numpy as np

from . import arcs as arcmod
from .model import Loop

KN_NONE, KN_EXTRUDE = 0, 2
F_ARC = 4


def _chains(x, y, kind, flags, rows, lid, arcs, e):
    """Pieces of consecutive selected rows (sorted row indices `rows`, their layers `lid`)."""
    if len(rows) == 0:
        return rows, np.zeros(0, np.int64), [], None
    # what separates two pieces: any travel or extrusion in between, or a retraction
    # (a zero-length prime such as Orca's `G1 X.. Y.. E.00001` at the seam does not)
    moving = np.cumsum((kind == 1) | (kind == KN_EXTRUDE) | ((kind == 3) & (e < 0)), dtype=np.int32)
    gap = rows[1:] - rows[:-1] > 1
    brk = np.zeros(len(rows) - 1, bool)
    if len(rows) > 1:
        brk = gap & (moving[rows[1:] - 1] - moving[rows[:-1]] > 0)
        brk |= lid[1:] != lid[:-1]
    del moving
    starts = np.flatnonzero(np.r_[True, brk])
    ends = np.r_[starts[1:], len(rows)]
    # points of every selected row (arcs expanded)
    n = np.ones(len(rows), np.int64)
    isarc = (flags[rows] & F_ARC) != 0
    apts = None
    if np.any(isarc) and len(arcs):
        ai = np.searchsorted(arcs[:, 0], rows[isarc])
        ai = np.minimum(ai, len(arcs) - 1)
        a = arcs[ai]
        na = arcmod.segment_counts(a[:, 5], a[:, 3])
        n[isarc] = na
        z0 = np.zeros(len(a))
        apts, _ = arcmod.points(a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5], z0, z0, na)
    off = np.cumsum(n) - n
    pts = np.empty((int(n.sum()), 2))
    plain = ~isarc
    pts[off[plain], 0] = x[rows[plain]]
    pts[off[plain], 1] = y[rows[plain]]
    if apts is not None:
        ar = np.flatnonzero(isarc)
        pos = np.repeat(off[ar], n[ar]) + (np.arange(int(n[ar].sum())) - np.repeat(np.cumsum(n[ar]) - n[ar], n[ar]))
        pts[pos] = apts[:, :2]
        last = off[ar] + n[ar] - 1
        pts[last, 0] = x[rows[ar]]
        pts[last, 1] = y[rows[ar]]
    # prepend each piece's start (where the move before it ended), all pieces at once
    r0 = rows[starts]
    prev = np.maximum(r0 - 1, 0)
    has0 = (r0 > 0) & np.isfinite(x[prev]) & np.isfinite(y[prev])
    a_pt = off[starts]
    b_pt = off[ends - 1] + n[ends - 1]
    cnt = b_pt - a_pt + has0
    total = int(cnt.sum())
    full = np.empty((total, 2))
    poff = np.cumsum(cnt) - cnt
    hs = np.flatnonzero(has0)
    full[poff[hs], 0] = x[prev[hs]]
    full[poff[hs], 1] = y[prev[hs]]
    src_len = b_pt - a_pt
    dst = np.repeat(poff + has0, src_len) + (np.arange(int(src_len.sum())) - np.repeat(np.cumsum(src_len) - src_len, src_len))
    src = np.repeat(a_pt, src_len) + (np.arange(int(src_len.sum())) - np.repeat(np.cumsum(src_len) - src_len, src_len))
    full[dst] = pts[src]
    seglen = np.zeros(total)
    if total > 1:
        seglen[1:] = np.hypot(np.diff(full[:, 0]), np.diff(full[:, 1]))
        seglen[poff] = 0.0
    cum = np.cumsum(seglen)
    plen = cum[poff + cnt - 1] - cum[poff]
    bounds = np.r_[poff, total].tolist()
    pieces = [Piece(full[a:b], float(ln)) for a, b, ln in zip(bounds[:-1], bounds[1:], plen.tolist())]
    last = poff + cnt - 1
    gapv = np.hypot(full[last, 0] - full[poff, 0], full[last, 1] - full[poff, 1])
    _chains.meta = (cnt, plen, gapv)
    return rows, starts, pieces, ends


class Piece:
    """A polyline and its length (kept so stitching never re-measures)."""

    __slots__ = ("pts", "length")

    def __init__(self, pts, length) -> None:
        self.pts = pts
        self.length = length

    @property
    def first(self) -> tuple[float, float]:
        return self.pts[0, 0], self.pts[0, 1]

    @property
    def last(self) -> tuple[float, float]:
        return self.pts[-1, 0], self.pts[-1, 1]


def marked_loops(x, y, e, kind, flags, rows, lid, fc, arcs, obj_rows, names, n_layers, lw) -> list[list[Loop]]:
    """Outer loops from the rows typed as external perimeter (rows sorted; lid/fc/obj_rows per row)."""
    out: list[list[Loop]] = [[] for _ in range(n_layers)]
    rows, starts, pieces, ends = _chains(x, y, kind, flags, rows, lid, arcs, e)
    if not pieces:
        return out
    prim = np.add.reduceat((fc == 1).astype(np.int64), starts) > 0
    lay = lid[starts]
    objs = [None] * len(pieces)
    if obj_rows is not None:
        o = obj_rows[starts]
        objs = [names[i] if i >= 0 else None for i in o.tolist()]
    # fast path: a layer whose pieces are each a closed outer loop needs no stitching
    cnt, plen, gapv = _chains.meta
    tc = max(2.0 * lw, 0.5)
    self_closed = (cnt >= 3) & (gapv <= tc) & (gapv <= 0.25 * plen) & prim
    bounds = np.flatnonzero(np.r_[True, lay[1:] != lay[:-1], True])
    all_closed = np.logical_and.reduceat(self_closed, bounds[:-1]).tolist()
    dup = ((gapv < 1e-6) & (cnt > 3)).tolist()
    layl = lay.tolist()
    for a, b, ok in zip(bounds[:-1].tolist(), bounds[1:].tolist(), all_closed):
        if ok:
            out[layl[a]] = [Loop(points=pieces[i].pts[:-1] if dup[i] else pieces[i].pts, object=objs[i])
                            for i in range(a, b)]
        else:
            out[layl[a]] = stitch(pieces[a:b], prim[a:b].tolist(), objs[a:b], lw)
    return out


def stitch(pieces, primary, objs, lw, source="marked") -> list[Loop]:
    tj = max(1.5 * lw, 0.3)
    tc = max(2.0 * lw, 0.5)
    hyp = math.hypot

    def closed(c) -> bool:
        if len(c.pts) < 3:
            return False
        (x0, y0), (x1, y1) = c.first, c.last
        gap = hyp(x1 - x0, y1 - y0)
        return gap <= tc and gap <= 0.25 * c.length

    def join(a, b) -> Piece:
        (ax, ay), (bx, by) = a.last, b.first
        d = hyp(bx - ax, by - ay)
        pts = np.vstack([a.pts, b.pts[1:] if d < 1e-9 else b.pts])
        return Piece(pts, a.length + b.length + d)

    chains = []  # [piece, primary, obj]
    for p, pr, ob in zip(pieces, primary, objs):
        if chains:
            q = chains[-1]
            (qx, qy), (px, py) = q[0].last, p.first
            if q[2] == ob and hyp(px - qx, py - qy) <= tj and not closed(q[0]):
                q[0] = join(q[0], p)
                q[1] = q[1] or pr
                continue
        chains.append([p, pr, ob])
    # join open chains end to start (pieces printed out of order)
    changed = True
    while changed and len(chains) > 1:
        changed = False
        opn = [i for i, c in enumerate(chains) if not closed(c[0])]
        if len(opn) < 2:
            break
        for i in opn:
            best, bd = None, tj
            ex, ey = chains[i][0].last
            for j in opn:
                if j == i or chains[j][2] != chains[i][2]:
                    continue
                sx, sy = chains[j][0].first
                d = hyp(sx - ex, sy - ey)
                if d <= bd:
                    best, bd = j, d
            if best is not None:
                ci, cj = chains[i], chains[best]
                ci[0] = join(ci[0], cj[0])
                ci[1] = ci[1] or cj[1]
                del chains[best]
                changed = True
                break
    prim_pts = [c[0].pts for c in chains if c[1]]
    allp = np.vstack(prim_pts) if len(prim_pts) > 1 else (prim_pts[0] if prim_pts else None)
    loops = []
    for pc, pr, ob in chains:
        cl = closed(pc)
        pts = pc.pts
        if not pr:
            if not cl:
                continue
            if allp is not None:
                d = np.min(np.hypot(allp[:, 0] - pts[0, 0], allp[:, 1] - pts[0, 1]))
                if d <= 1.2 * lw:
                    continue
        if cl and len(pts) > 3:
            (x0, y0), (x1, y1) = pc.first, pc.last
            if hyp(x1 - x0, y1 - y0) < 1e-6:
                pts = pts[:-1]
        loops.append(Loop(points=pts, object=ob, source=source, closed=cl))
    return loops


def point_in_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule, vectorised over points and edges."""
    x, y = pts[:, 0:1], pts[:, 1:2]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    cond = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (np.count_nonzero(cond & (x < xi), axis=1) % 2) == 1


def geometry_loops(x, y, e, kind, flags, rows, lid, arcs, obj_rows, names, n_layers, lw) -> list[list[Loop]]:
    """Outer loops of files without feature markers, from the extruding rows' geometry."""
    out: list[list[Loop]] = [[] for _ in range(n_layers)]
    rows, starts, pieces, ends = _chains(x, y, kind, flags, rows, lid, arcs, e)
    if not pieces:
        return out
    lay = lid[starts]
    objs = [None] * len(pieces)
    if obj_rows is not None:
        o = obj_rows[starts]
        objs = [names[i] if i >= 0 else None for i in o.tolist()]
    tc = max(2.0 * lw, 0.5)
    bounds = np.flatnonzero(np.r_[True, lay[1:] != lay[:-1], True])
    for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist()):
        cand = []
        for k, (pc, ob) in enumerate(zip(pieces[a:b], objs[a:b])):
            p = pc.pts
            if len(p) >= 4 and np.hypot(*(p[-1] - p[0])) <= tc and pc.length > 4 * tc:
                cand.append((p, ob, k))
        if not cand:
            continue
        # the layer's extrusion as segment midpoints, each tagged with its piece: to tell a
        # hole (nothing printed inside but the loop itself) from a solid island's inner loop
        mids, owner = [], []
        for k, pc in enumerate(pieces[a:b]):
            p = pc.pts
            if len(p) > 1:
                mids.append(0.5 * (p[1:] + p[:-1]))
                owner.append(np.full(len(p) - 1, k))
        sample = np.vstack(mids) if mids else np.zeros((0, 2))
        sown = np.concatenate(owner) if owner else np.zeros(0, np.int64)
        if len(sample) > 3000:
            step = len(sample) // 3000 + 1
            sample, sown = sample[::step], sown[::step]
        out[int(lay[a])] = _outer_of(cand, sample, sown, lw)
    return out


def _outer_of(cand, sample, sown, lw) -> list[Loop]:
    k = len(cand)
    polys = [c[0] for c in cand]
    area = np.array([abs(_area(p)) for p in polys])
    inside = np.zeros((k, k), bool)  # inside[i, j]: loop i lies in loop j
    for j in range(k):
        firsts = np.array([polys[i][len(polys[i]) // 2] for i in range(k)])
        inside[:, j] = point_in_polygon(firsts, polys[j])
        inside[j, j] = False
    inside &= area[:, None] < area[None, :]
    removed = np.zeros(k, bool)
    # skirt-like loops: they enclose others but stay far from them
    for j in np.argsort(-area):
        kids = np.flatnonzero(inside[:, j] & ~removed)
        if len(kids):
            kp = np.vstack([polys[i] for i in kids])
            pj = polys[j]
            step = max(1, len(kp) // 300)
            d = np.min(np.hypot(kp[::step, None, 0] - pj[None, :, 0], kp[::step, None, 1] - pj[None, :, 1]))
            if d > 2.5 * lw:
                removed[j] = True
    keep = []
    for i in range(k):
        if removed[i]:
            continue
        parents = np.flatnonzero(inside[i] & ~removed)
        children = np.flatnonzero(inside[:, i] & ~removed)
        if len(parents) == 0:
            keep.append(i)
        elif len(children) == 0:
            # a hole is at least ~3 line widths across (2 x area / perimeter), so closed
            # gap-fill slivers are not holes
            wide = 2.0 * area[i] / max(_length(polys[i]), 1e-9) >= 1.5 * lw
            others = sown != cand[i][2]
            pin = point_in_polygon(sample[others], polys[i])
            if wide and np.count_nonzero(pin) <= 2:
                keep.append(i)
    return [Loop(points=polys[i][:-1] if np.hypot(*(polys[i][-1] - polys[i][0])) < 1e-6 else polys[i],
                 object=cand[i][1], source="geometry", closed=True) for i in keep]


def _length(p) -> float:
    d = np.diff(np.vstack([p, p[:1]]), axis=0)
    return float(np.hypot(d[:, 0], d[:, 1]).sum())


def _area(p) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
