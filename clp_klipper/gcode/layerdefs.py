"""Where layers start: from the slicer's layer markers, else from the Z levels that carry extrusion.

Each function returns the layer starts as [(line index, z, height or None, slicer's layer
number or None)] in print order; a layer runs to the line before the next start.
"""
from __future__ import annotations

import numpy as np

from . import scan_markers as sm


_LAYER_KEY = {"prusaslicer": sm.K_LAYER_CHANGE, "orca": sm.K_LAYER_CHANGE, "bambu": sm.K_CHANGE_LAYER,
              "cura": sm.K_LAYER_N, "simplify3d": sm.K_S3D_LAYER, "kisslicer": sm.K_KISS_LAYER}
_LAYER_ORDER = (sm.K_LAYER_CHANGE, sm.K_CHANGE_LAYER, sm.K_LAYER_N, sm.K_S3D_LAYER, sm.K_KISS_LAYER, sm.K_NEXT_LAYER)


def marker_layers(acc, M, dialect: str, line, ext, z):
    """Layer starts from the slicer's markers: [(line_idx, z, height|None, slicer_layer|None)]."""
    mline, mkey, mnum, msid = M
    present = set(np.unique(mkey).tolist())
    key = _LAYER_KEY.get(dialect)
    if key not in present:
        key = next((k for k in _LAYER_ORDER if k in present), None)
    if key is None:
        if acc.stats_layers:
            return _with_z([(ln, None, None, n) for ln, n in acc.stats_layers], line, ext, acc, z)
        return []
    sel = mkey == key
    Ls = mline[sel]
    nxt = np.append(Ls[1:], np.iinfo(np.int64).max)

    def first_after(keys):
        s_ = np.isin(mkey, keys)
        ml, mv = mline[s_], mnum[s_]
        if not len(ml):
            return [None] * len(Ls)
        j = np.searchsorted(ml, Ls, "right")
        ok = j < len(ml)
        jj = np.minimum(j, len(ml) - 1)
        ok &= ml[jj] < nxt
        return [float(v) if o and v == v else None for v, o in zip(mv[jj].tolist(), ok.tolist())]

    if key == sm.K_S3D_LAYER:
        zs = mnum[sel].tolist()
        sls = msid[sel].tolist()
    elif key == sm.K_KISS_LAYER:
        # one marker per Z of each object: objects with different layer heights interleave,
        # each marker giving its own Z and thickness on its line
        zs = mnum[sel].tolist()
        sls = [None] * len(Ls)
        th = mkey == sm.K_KISS_THICK
        tl, tv = mline[th], mnum[th]
        j = np.minimum(np.searchsorted(tl, Ls), max(len(tl) - 1, 0))
        hs = [float(tv[k]) if len(tl) and tl[k] == L else None for k, L in zip(j.tolist(), Ls.tolist())]
        return _with_z(list(zip(Ls.tolist(), zs, hs, sls)), line, ext, acc, z)
    else:
        zs = first_after((sm.K_Z, sm.K_Z_HEIGHT))
        sls = [int(v) for v in mnum[sel].tolist()] if key in (sm.K_LAYER_N, sm.K_NEXT_LAYER) else [None] * len(Ls)
    hs = first_after((sm.K_HEIGHT, sm.K_LAYER_HEIGHT))
    out = list(zip(Ls.tolist(), zs, hs, sls))
    return _with_z(out, line, ext, acc, z)


def _with_z(out, line, ext, acc, z):
    """Drop layers that extrude nothing (their lines join the layer before); fill Z from extrusion."""
    if not out:
        return out
    Ls = np.array([o[0] for o in out], np.int64)
    el = line[ext]
    nxt = np.append(Ls[1:], 1 << 62)
    cnt = np.searchsorted(el, nxt) - np.searchsorted(el, Ls)
    first = np.searchsorted(el, Ls)
    zext = z[ext]
    keep = []
    for o, c, fi in zip(out, cnt.tolist(), first.tolist()):
        if c <= 0:
            continue
        if o[1] is None:
            o = (o[0], round(float(zext[fi]), 4), o[2], o[3])
        keep.append(o)
    if len(keep) < len(out):
        acc.dropped = len(out) - len(keep)
    return keep


def z_layers(line, z, ext, flags, vase_hint):
    """No markers: a layer starts where extrusion reaches a new, higher Z (hops carry no extrusion)."""
    ei = np.flatnonzero(ext)
    if len(ei) == 0:
        return []
    ze = z[ei].astype(np.float64)
    ok = np.isfinite(ze)
    ei, ze = ei[ok], ze[ok]
    zm = np.maximum.accumulate(ze)
    inc = np.flatnonzero(np.r_[True, zm[1:] > zm[:-1] + 1e-6])
    steps = np.diff(zm[inc])
    first_rows = []
    vase = vase_hint or (len(steps) > 20 and np.median(steps) < 0.02)
    if vase:
        # vase mode: Z rises along every move; a layer is one layer height of the spiral,
        # counted from the last flat layer (layer height from the flat bottom layers)
        big = steps[steps >= 0.03]
        h = float(np.median(big)) if len(big) else 0.2
        cur = -1e9
        for i in inc.tolist():
            if zm[i] > cur + 1e-6:
                first_rows.append(i)
                cur = zm[i] if cur < -1e8 or zm[i] - cur >= 0.9 * h and _flat_after(ze, i) else \
                    cur + h * max(1.0, np.ceil((zm[i] - cur) / h - 1e-6))
    else:
        cur = -1e9
        for i in inc.tolist():
            if zm[i] >= cur + 0.02:
                first_rows.append(i)
                cur = zm[i]
    out = []
    for j, i in enumerate(first_rows):
        r = ei[i]
        if j == 0:
            start = int(line[r])
            # include the move that brought Z to the first layer
            zz = z[:r + 1]
            ch = np.flatnonzero(np.abs(np.diff(zz.astype(np.float64))) > 1e-6)
            if len(ch):
                start = int(line[ch[-1] + 1])
        else:
            start = int(line[ei[first_rows[j] - 1]]) + 1
        # a layer's Z is the top of its extrusion (the same value for flat layers; the end of
        # the turn in vase mode, as PrusaSlicer's ;Z: says)
        top = zm[first_rows[j + 1] - 1] if j + 1 < len(first_rows) else zm[-1]
        out.append((start, round(float(top), 4), None, None))
    return out


def _flat_after(ze, i, n=5) -> bool:
    """Is the extrusion from row i on flat (a normal layer, not a spiral turn)?"""
    seg = ze[i:i + n]
    return bool(len(seg) > 1 and np.ptp(seg) < 1e-6)


def last_end(layers_def, line, ext, hooks) -> int:
    L = layers_def[-1][0]
    el = line[ext]
    last = int(el[-1]) if len(el) else L
    later = [h for h in hooks if h > last]
    if later:
        # clp prepare's hooks after the last layer belong to it
        last = max(last, max(later[:2]))
    return max(last, L)
