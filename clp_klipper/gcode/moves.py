"""Per-move arrays of one layer, for drawing and simulating its extrusion lines.

    mv = layer_moves(pf, pf.layer(12))
    ext = mv.kind == EXTRUDE
    segments = np.column_stack([mv.x0, mv.y0, mv.x1, mv.y1])[ext]

Only that layer's bytes are parsed (the same vectorised scanner as the index), starting
from the layer's `start_state`. Arcs (G2/G3) are split into chords (<= 0.5 mm, <= 10 deg);
each chord carries its share of the arc's E.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import arcs as arcmod
from .model import Layer, PrintFile

NONE, TRAVEL, EXTRUDE, RETRACT = 0, 1, 2, 3
KIND_NAMES = ("none", "travel", "extrude", "retract")


@dataclass
class Moves:
    x0: np.ndarray
    y0: np.ndarray
    z0: np.ndarray
    x1: np.ndarray
    y1: np.ndarray
    z1: np.ndarray
    e: np.ndarray          # filament mm of the move (relative; retractions negative)
    f: np.ndarray          # effective (modal) feedrate, mm/min
    kind: np.ndarray       # uint8: TRAVEL, EXTRUDE, RETRACT
    feature: np.ndarray    # object array: the slicer's feature type (lower case) or None
    object: np.ndarray     # object array: object label or None
    line: np.ndarray       # 1-based line number of the G-code line the move comes from

    def __len__(self) -> int:
        return len(self.x0)

    @property
    def kind_names(self) -> list[str]:
        return [KIND_NAMES[k] for k in self.kind.tolist()]


def layer_moves(pf: PrintFile, layer: Layer) -> Moves:
    from .assemble import F_ARC, KIND_MASK, comment_labels, features, labels
    from .index import Indexer, Modes  # late: index imports this module

    text = bytes(pf.data[layer.byte_start:layer.byte_end])
    ix = Indexer(text, pf.path, initial_abs_e=layer.start_state.absolute_e, dtype=np.float64)
    st = layer.start_state
    ix.carry.x = st.x if st.x is not None else np.nan
    ix.carry.y = st.y if st.y is not None else np.nan
    ix.carry.z = st.z if st.z is not None else np.nan
    ix.carry.e = st.e
    ix.carry.f = st.f if st.f is not None else np.nan
    ix.initial_modes = ix.carry.modes = Modes(st.absolute_xyz, st.absolute_e, st.e_mode_declared,
                                               st.fw_retracted, st.fan)
    ix.run_only(check=False)
    acc = ix.acc
    if acc.n_rows == 0:
        return _empty()
    line = np.concatenate(acc.line).astype(np.int64)
    x = np.concatenate(acc.x)
    y = np.concatenate(acc.y)
    z = np.concatenate(acc.z)
    e = np.concatenate(acc.e).astype(np.float64)
    f = np.concatenate(acc.f).astype(np.float64)
    flags = np.concatenate(acc.flags)
    arcs = np.concatenate(acc.arcs) if acc.arcs else np.zeros((0, 10))
    kind = flags & KIND_MASK
    x0 = np.concatenate([[ix_init(st.x)], x[:-1]])
    y0 = np.concatenate([[ix_init(st.y)], y[:-1]])
    z0 = np.concatenate([[ix_init(st.z)], z[:-1]])
    # features and objects per row
    k = layer.index - 1
    feat0 = pf.feature_at_start[k] if k < len(pf.feature_at_start) else None
    obj0 = pf.object_at_start[k] if k < len(pf.object_at_start) else None
    fl, fs = features(acc.mk.finish())
    feats = [(a, acc.mk.strings[b]) for a, b in zip(fl.tolist(), fs.tolist())]
    feature = _per_row(line, feats, feat0)
    comment_labels(acc)
    names, lab_lines, lab_ids, _ = labels(acc)
    labs = [(int(a), names[b] if b >= 0 else None) for a, b in zip(lab_lines.tolist(), lab_ids.tolist())]
    obj = _per_row(line, labs, obj0)
    keep = kind != NONE
    isarc = (flags & F_ARC) != 0
    if np.any(isarc & keep) and len(arcs):
        return _expand(x0, y0, z0, x, y, z, e, f, kind, feature, obj, line, keep, isarc, arcs, layer.line_start)
    sel = np.flatnonzero(keep)
    return Moves(x0[sel], y0[sel], z0[sel], x[sel].astype(np.float64), y[sel].astype(np.float64),
                 z[sel].astype(np.float64), e[sel], f[sel], kind[sel].astype(np.uint8), feature[sel], obj[sel],
                 line[sel] + layer.line_start)


def ix_init(v) -> float:
    return np.nan if v is None else v


def _per_row(line, events, initial):
    out = np.empty(len(line), object)
    if not events:
        out[:] = initial
        return out
    el = np.array([a for a, _ in events], np.int64)
    vals = np.empty(len(events) + 1, object)
    vals[0] = initial
    vals[1:] = [b for _, b in events]
    k = np.searchsorted(el, line, "right")
    return vals[k]


def _expand(x0, y0, z0, x, y, z, e, f, kind, feature, obj, line, keep, isarc, arcs, line0):
    rows = np.flatnonzero(keep)
    n = np.ones(len(rows), np.int64)
    ra = isarc[rows]
    ai = np.searchsorted(arcs[:, 0], rows[ra])
    a = arcs[ai]
    na = arcmod.segment_counts(a[:, 5], a[:, 3])
    n[ra] = na
    total = int(n.sum())
    owner = np.repeat(rows, n)
    off = np.cumsum(n) - n
    X1 = np.empty(total)
    Y1 = np.empty(total)
    Z1 = np.empty(total)
    X1[off[~ra]] = x[rows[~ra]]
    Y1[off[~ra]] = y[rows[~ra]]
    Z1[off[~ra]] = z[rows[~ra]]
    ar_rows = rows[ra]
    pts, own = arcmod.points(a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5], z0[ar_rows], z[ar_rows].astype(np.float64), na)
    pos = np.repeat(off[ra], na) + (np.arange(int(na.sum())) - np.repeat(np.cumsum(na) - na, na))
    X1[pos], Y1[pos], Z1[pos] = pts[:, 0], pts[:, 1], pts[:, 2]
    last = off[ra] + na - 1
    X1[last], Y1[last], Z1[last] = x[ar_rows], y[ar_rows], z[ar_rows]
    X0 = np.empty(total)
    Y0 = np.empty(total)
    Z0 = np.empty(total)
    X0[1:], Y0[1:], Z0[1:] = X1[:-1], Y1[:-1], Z1[:-1]
    X0[off], Y0[off], Z0[off] = x0[rows], y0[rows], z0[rows]
    share = np.repeat(1.0 / n, n)
    return Moves(X0, Y0, Z0, X1, Y1, Z1, e[owner] * share, f[owner], kind[owner].astype(np.uint8),
                 feature[owner], obj[owner], line[owner] + line0)


def _empty() -> Moves:
    z = np.zeros(0)
    o = np.empty(0, object)
    return Moves(z, z, z, z, z, z, z, z, np.zeros(0, np.uint8), o, o, np.zeros(0, np.int64))
