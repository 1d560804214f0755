"""The second half of the index: from the row table of the whole file to the layer model.

`finish(ix)` runs named steps over the rows `Indexer` collected: join the chunks, settle
the E mode, find the layers, reduce the rows per layer (extrusion, bounding box, feedrates,
time), place objects, read the header facts, chain the external perimeters, take the
machine state at every layer boundary, and check the file's end and its placeholders.
Large arrays are dropped as soon as the last step that needs them is done (peak memory
is a benchmark figure).
"""
from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass

import numpy as np

from ..errors import GcodeError
from . import header as hdr
from . import layerdefs
from . import loops as loopmod
from . import scan_markers as sm
from .model import Layer, MachineState, ObjectDef, Placeholder, PrintFile

# row flags (index.py writes them)
KIND_MASK = 3
KN_NONE, KN_TRAVEL, KN_EXTRUDE, KN_RETRACT = 0, 1, 2, 3
F_ARC, F_ABS_E, F_ABS_XYZ, F_SET, F_HAS_E = 4, 8, 16, 32, 64

PRIMARY_OUTER = {"external perimeter", "outer wall", "wall-outer", "outer perimeter", "perimeter path"}
OVERHANG_OUTER = {"overhang perimeter", "overhang wall"}


class _Rows:
    """The row table of the whole file (chunks joined); attributes are set to None when done."""

    def __init__(self, acc) -> None:
        # one column at a time, each chunk list dropped as soon as it is joined (peak memory)
        for name in ("line", "x", "y", "z", "e", "ec", "f", "t", "flags"):
            setattr(self, name, np.concatenate(getattr(acc, name)))
            setattr(acc, name, None)
        self.arcs = np.concatenate(acc.arcs) if acc.arcs else np.zeros((0, 10))
        self.kind = self.flags & KIND_MASK
        self.ext = self.kind == KN_EXTRUDE


@dataclass
class _Spans:
    """Layers as line ranges [Ls, Le] and row ranges [rb, re_)."""

    defs: list            # [(line index, z, height|None, slicer layer|None)]
    Ls: np.ndarray
    Le: np.ndarray
    rb: np.ndarray
    re_: np.ndarray
    last_end: int

    @property
    def n(self) -> int:
        return len(self.Ls)


def finish(ix) -> PrintFile:
    acc, data = ix.acc, ix.data
    if acc.n_rows == 0 or not any(np.any((f & KIND_MASK) != KN_NONE) for f in acc.flags):
        raise GcodeError("no G0/G1/G2/G3 moves: this is not a G-code file (give the slicer's .gcode output)")
    rows = _Rows(acc)
    head = bytes(data[: 1 << 16]).decode("latin-1")
    tail = bytes(data[max(0, len(data) - (1 << 18)):]).decode("latin-1")
    text = head + "\n" + tail
    slicer, dialect = hdr.slicer(head)
    if slicer == "unknown":
        slicer, dialect = hdr.slicer(tail)
    warnings: list[str] = []
    redo = _settle_e_mode(ix, rows, warnings)
    if redo is not None:
        return redo
    M = acc.mk.finish()
    spans = _find_layers(acc, M, dialect, rows, text, warnings)
    nL = spans.n
    states = _boundary_states(ix, rows, spans)
    ei = np.flatnonzero(rows.ext[int(spans.rb[0]):int(spans.re_[-1])]) + int(spans.rb[0])  # extruding rows in layers
    le = (np.searchsorted(spans.rb, ei, "right") - 1).astype(np.int32)                  # their layers
    sums = _layer_sums(acc, rows, spans, ei, le)
    names, lab_lines, lab_ids, objects, obj_ext, layer_objs = _place_objects(acc, rows.line, ei, le, nL)
    facts = hdr.facts(text)
    feat_lines, feat_sid = _features(M)
    code = _outer_codes(acc, feat_sid)
    lw = _outer_width(M, acc.mk.text, feat_lines, code) or facts.width
    vase = facts.vase or _vase_from_rows(rows, ei)
    rows.z = None
    e_mode = _e_mode(rows, ei)
    loops = _outer_loops(rows, ei, le, feat_lines, code, obj_ext, names, nL, lw or 1.125 * facts.nozzle, warnings)
    end_row_byte = _after_last_extrusion(ix, rows)
    del rows, ei, le
    layers, feat_at_start, obj_at_start = _build_layers(ix, spans, sums, states, loops, layer_objs,
                                                        feat_lines, feat_sid, lab_lines, lab_ids, names)
    _unclosed_warnings(layers, warnings)
    placeholders = _placeholders(acc, spans, warnings)
    truncated = _truncation(ix, slicer, head, end_row_byte, len(layers) + acc.dropped, layers, warnings)
    prepared = bool(acc.hooks) or "; clp-klipper prepared" in head
    return PrintFile(path=ix.path, data=data, slicer=slicer, dialect=dialect, e_mode=e_mode, layers=layers,
                     total_time_s=round(sums.total_time, 2), line_count=ix.n_lines, objects=objects,
                     uses_arcs=sums.uses_arcs, uses_fw_retract=acc.uses_fw, vase_mode=vase,
                     nozzle_diameter=facts.nozzle, filament_diameter=facts.filament, line_width=lw, bed=facts.bed,
                     prepared=prepared, warnings=warnings, placeholders=placeholders, truncated=truncated,
                     feature_at_start=feat_at_start, object_at_start=obj_at_start,
                     outer_features=sorted(PRIMARY_OUTER | OVERHANG_OUTER))


# ----------------------------------------------------------------------------- steps

def _settle_e_mode(ix, rows: _Rows, warnings: list[str]) -> PrintFile | None:
    """E mode never declared: guess from the E words; a relative-looking file is indexed again."""
    declared = any(m.e_declared for _, m in ix.acc.modes)
    if declared or not ix.initial_abs_e:
        return None
    # read as absolute, a relative file's E words often stand still or go back; an
    # absolute file's only do so at its retractions
    emv = (rows.flags & F_HAS_E) != 0
    n_e = int(np.count_nonzero(emv))
    back = int(np.count_nonzero(emv & (rows.e <= 1e-12)))
    if n_e > 20 and back > 0.25 * n_e:
        redo = type(ix)(ix.data, ix.path, initial_abs_e=False)
        redo.run_only()
        pf = finish(redo)
        pf.warnings.insert(0, "the file never sets M82/M83: its E values read as relative extrusion")
        return pf
    warnings.append("the file never sets M82/M83: E taken as absolute (the firmware default)")
    return None


def _e_mode(rows: _Rows, ei) -> str:
    """The E mode the printed moves were written in."""
    ae = (rows.flags[ei] & F_ABS_E) != 0
    return "absolute" if ae.all() else "relative" if not ae.any() else "mixed"


def _find_layers(acc, M, dialect: str, rows: _Rows, text: str, warnings: list[str]) -> _Spans:
    line = rows.line
    defs = layerdefs.marker_layers(acc, M, dialect, line, rows.ext, rows.z)
    if not defs:
        defs = layerdefs.z_layers(line, rows.z, rows.ext, rows.flags, hdr.vase_header(text))
        if defs:
            warnings.append("no layer markers: layers taken from the Z levels that carry extrusion")
    if not defs:
        raise GcodeError("no extruding moves: nothing is printed in this file")
    Ls = np.array([d[0] for d in defs], np.int64)
    last = layerdefs.last_end(defs, line, rows.ext, acc.hooks)
    Le = np.append(Ls[1:] - 1, last)
    # layers are contiguous line ranges, hence contiguous row ranges [rb, re_)
    rb = np.searchsorted(line, Ls.astype(line.dtype))
    re_ = np.searchsorted(line, Le.astype(line.dtype), "right")
    return _Spans(defs, Ls, Le, rb, re_, last)


@dataclass
class _States:
    rr: np.ndarray        # row of the last move before each boundary (-1: none)
    kk: np.ndarray        # mode event in force at each boundary (-1: the initial modes)
    xs: list
    ys: list
    zs: list
    es: list
    fs: list


def _boundary_states(ix, rows: _Rows, sp: _Spans) -> _States:
    """Machine position and modes before each layer and after it, all boundaries at once."""
    line = rows.line
    mode_lines = np.array([m[0] for m in ix.acc.modes], np.int64)
    qs = np.concatenate([sp.Ls - 1, sp.Le]).astype(np.int64)
    rr = np.searchsorted(line, qs.astype(line.dtype), "right") - 1
    kk = np.searchsorted(mode_lines, qs, "right") - 1
    r = np.maximum(rr, 0)
    st = _States(rr, kk, np.round(rows.x[r].astype(np.float64), 4).tolist(),
                 np.round(rows.y[r].astype(np.float64), 4).tolist(), np.round(rows.z[r].astype(np.float64), 4).tolist(),
                 np.round(rows.ec[r], 6).tolist(), np.round(rows.f[r].astype(np.float64), 3).tolist())
    rows.ec = None
    return st


@dataclass
class _Sums:
    extrusion: np.ndarray
    bbox: np.ndarray      # (nL, 4), NaN where a layer extrudes nothing
    feedrates: np.ndarray  # (nL, 2)
    times: np.ndarray
    total_time: float
    uses_arcs: bool


def _layer_sums(acc, rows: _Rows, sp: _Spans, ei, le) -> _Sums:
    """Segment reductions over the extruding rows of each layer; times over all its rows."""
    nL = sp.n
    x, y, f, arcs = rows.x, rows.y, rows.f, rows.arcs
    extrusion = np.bincount(le, weights=rows.e[ei], minlength=nL)
    # bbox of extruding rows: start and end points, arc extremes (float32, one column at a time)
    bbox = np.full((nL, 4), np.nan)
    fr = np.full((nL, 2), np.nan)
    if len(le):
        gs = np.flatnonzero(np.r_[True, le[1:] != le[:-1]])
        gl = le[gs]
        eprev = np.maximum(ei - 1, 0)
        arc_pos = arc_ext = None
        if len(arcs):
            ar = arcs[:, 0].astype(np.int64)
            j = np.searchsorted(ei, ar)
            hit = (j < len(ei)) & (ei[np.minimum(j, len(ei) - 1)] == ar)
            arc_pos, arc_ext = j[hit], arcs[hit]
        for axis, arr_ in enumerate((x, y)):
            a, b = arr_[ei], arr_[eprev]          # gathered once for the min and the max
            for col, red in ((axis, np.fmin), (axis + 2, np.fmax)):
                v = red(a, b, out=a if red is np.fmax else None)
                if arc_pos is not None and len(arc_pos):
                    v[arc_pos] = red(v[arc_pos], arc_ext[:, 6 + col].astype(v.dtype))
                bbox[gl, col] = red.reduceat(v, gs)
                del v
            del a, b
        fe = f[ei]
        fr[gl, 0] = np.fmin.reduceat(fe, gs)
        fr[gl, 1] = np.fmax.reduceat(fe, gs)
        del fe, eprev
    rows.f = None
    t = rows.t
    rb, re_ = sp.rb, sp.re_
    r1 = int(re_[-1])
    times = np.add.reduceat(t, rb, dtype=np.float64) if len(t) else np.zeros(nL)
    times[re_ <= rb] = 0.0
    # reduceat sums rb[k]..rb[k+1]; the last layer stops at its own end
    tail_t = float(t[r1:].sum(dtype=np.float64)) if r1 < len(t) else 0.0
    times[-1] -= tail_t
    total_time = float(t.sum(dtype=np.float64))
    rows.t = None
    if acc.dwell:
        dl = np.array([d[0] for d in acc.dwell])
        ds = np.array([d[1] for d in acc.dwell])
        total_time += float(ds.sum())
        dk = np.searchsorted(sp.Ls, dl, "right") - 1
        ok = (dk >= 0) & (dl <= sp.last_end)
        times += np.bincount(dk[ok], weights=ds[ok], minlength=nL)
    return _Sums(extrusion, bbox, fr, times, total_time, bool(len(arcs)))


def _place_objects(acc, line, ei, le, nL):
    """Object labels: names, label events, the object of each extruding row, the objects of each layer."""
    comment_labels(acc)
    names, lab_lines, lab_ids, objects = labels(acc)
    obj_ext = None
    if len(lab_lines):
        k = np.searchsorted(lab_lines, line[ei], "right") - 1
        obj_ext = np.where(k >= 0, lab_ids[np.maximum(k, 0)], -1)
    layer_objs: list[list[str]] = [[] for _ in range(nL)]
    if obj_ext is not None and len(le):
        pairs = np.unique(le.astype(np.int64) * (len(names) + 1) + (obj_ext + 1))
        for p in pairs.tolist():
            li_, oi = divmod(p, len(names) + 1)
            if oi > 0:
                layer_objs[li_].append(names[oi - 1])
    return names, lab_lines, lab_ids, objects, obj_ext, layer_objs


def _outer_codes(acc, feat_sid) -> np.ndarray:
    """Per feature marker: 1 external perimeter, 2 overhang piece of it, 0 other."""
    strings = acc.mk.strings
    str_code = np.array([1 if nm in PRIMARY_OUTER else 2 if nm in OVERHANG_OUTER else 0 for nm in strings] or [0],
                        np.int8)
    return str_code[feat_sid] if len(feat_sid) else np.zeros(0, np.int8)


def _vase_from_rows(rows: _Rows, ei) -> bool:
    """Vase mode the header does not state: Z rises along most extruding moves."""
    n_ext = int(np.count_nonzero(rows.ext))
    if n_ext <= 50:
        return False
    ez = ei[1:] if len(ei) and ei[0] == 0 else ei     # ei is sorted: only its first can be row 0
    dzr = np.abs(rows.z[ez] - rows.z[ez - 1])
    return bool(np.count_nonzero(dzr > 1e-5) > 0.3 * n_ext)


def _outer_loops(rows: _Rows, ei, le, feat_lines, code, obj_ext, names, nL, lwu, warnings):
    """The external perimeters of every layer: from the marked rows, else from geometry."""
    x, y, e, kind, flags, arcs = rows.x, rows.y, rows.e, rows.kind, rows.flags, rows.arcs
    if len(feat_lines) and np.any(code == 1):
        k = np.searchsorted(feat_lines, rows.line[ei], "right") - 1
        fc = code[np.maximum(k, 0)]
        fc[k < 0] = 0
        del k
        sel = fc > 0
        return loopmod.marked_loops(x, y, e, kind, flags, ei[sel], le[sel], fc[sel], arcs,
                                    None if obj_ext is None else obj_ext[sel], names, nL, lwu)
    out = loopmod.geometry_loops(x, y, e, kind, flags, ei, le, arcs, obj_ext, names, nL, lwu)
    if nL:
        warnings.append("no external-perimeter markers: outer loops derived from geometry")
    return out


def _after_last_extrusion(ix, rows: _Rows) -> int:
    """Byte offset just past the file's last extruding move (where the end G-code begins)."""
    ext = rows.ext
    if not len(ext) or not ext.any():
        return 0
    last = len(ext) - 1 - int(np.argmax(ext[::-1]))      # no index array: memory peaks here
    ln = int(rows.line[last]) + 1
    return int(ix.starts[ln]) if ln < ix.n_lines else len(ix.data)


def _build_layers(ix, sp: _Spans, sums: _Sums, st: _States, loops, layer_objs,
                  feat_lines, feat_sid, lab_lines, lab_ids, names):
    """The Layer objects, plus the feature and object open at each layer's start."""
    acc, data = ix.acc, ix.data
    nL, ln_total = sp.n, ix.n_lines
    strings = acc.mk.strings

    kk, rr = st.kk.tolist(), st.rr.tolist()
    modes = [m for _, m in acc.modes]

    def state(q: int) -> MachineState:
        md = modes[kk[q]] if kk[q] >= 0 else ix.initial_modes
        if rr[q] < 0:
            return _state(None, None, None, 0.0, None, md)
        return _state(_nn(st.xs[q]), _nn(st.ys[q]), _nn(st.zs[q]), st.es[q], _nn(st.fs[q]), md)

    starts = ix.starts
    b0s = starts[sp.Ls].astype(np.int64).tolist()
    nxt = sp.Le + 1
    b1s = np.where(nxt < ln_total, starts[np.minimum(nxt, ln_total - 1)].astype(np.int64), len(data)).tolist()
    fis = (np.searchsorted(feat_lines, sp.Ls, "right") - 1).tolist() if len(feat_lines) else [-1] * nL
    ois = (np.searchsorted(lab_lines, sp.Ls, "right") - 1).tolist() if len(lab_lines) else [-1] * nL
    bbr = np.round(sums.bbox, 4).tolist()
    bbok = np.isfinite(sums.bbox).all(axis=1).tolist()
    frr = np.round(sums.feedrates, 3).tolist()
    frok = np.isfinite(sums.feedrates).all(axis=1).tolist()
    exr = np.round(sums.extrusion, 5).tolist()
    tmr = np.round(sums.times, 3).tolist()
    Lel = sp.Le.tolist()
    layers: list[Layer] = []
    prev_z = 0.0
    feat_at_start, obj_at_start = [], []
    for k, (L, zk, hk, sl) in enumerate(sp.defs):
        h = hk if hk is not None else (zk - prev_z if k else zk)
        layers.append(Layer(
            index=k + 1, z=round(zk, 4), height=round(h, 4), line_start=L + 1, line_end=Lel[k] + 1,
            byte_start=b0s[k], byte_end=b1s[k], extrusion_mm=exr[k], bbox=tuple(bbr[k]) if bbok[k] else None,
            objects=layer_objs[k], loops=loops[k], time_s=tmr[k],
            start_state=state(k), end_state=state(nL + k), slicer_layer=sl,
            feedrates=tuple(frr[k]) if frok[k] else None))
        prev_z = zk
        feat_at_start.append(strings[feat_sid[fis[k]]] if fis[k] >= 0 else None)
        oi = ois[k]
        obj_at_start.append(names[lab_ids[oi]] if oi >= 0 and lab_ids[oi] >= 0 else None)
    return layers, feat_at_start, obj_at_start


_STATE_FIELDS = tuple(f.name for f in dataclasses.fields(MachineState))


def _state(x, y, z, e, f, md) -> MachineState:
    """MachineState(x, y, z, e, f, *modes), built without the frozen dataclass's __init__
    (it sets each field through object.__setattr__: two per layer add up on big files)."""
    st = object.__new__(MachineState)
    st.__dict__.update(zip(_STATE_FIELDS, (x, y, z, e, f, md.abs_xyz, md.abs_e, md.e_declared, md.fw, md.fan)))
    return st


def _unclosed_warnings(layers, warnings) -> None:
    for lay in layers:
        if any(not lp.closed for lp in lay.loops):
            warnings.append(f"layer {lay.index}: an external perimeter could not be stitched shut")


def _placeholders(acc, sp: _Spans, warnings: list[str]) -> list[Placeholder]:
    """Words the slicer left unexpanded (`Y{machine_depth}`): where they are and what firmware does."""
    if not acc.placeholders:
        return []
    out = []
    Ls1, Le1 = (sp.Ls + 1).tolist(), (sp.Le + 1).tolist()
    for ln, word, text in sorted(acc.placeholders):
        k = int(np.searchsorted(sp.Ls + 1, ln, "right")) - 1
        layer = k + 1 if 0 <= k < len(Ls1) and Ls1[k] <= ln <= Le1[k] else None
        out.append(Placeholder(ln, word, text, layer))
    first = out[0]
    where = f"in layer {first.layer}" if first.layer else "outside the printed layers"
    more = f" (and {len(out) - 1} more such line{'s' if len(out) > 2 else ''})" if len(out) > 1 else ""
    warnings.append(
        f"line {first.line}: {first.text!r} keeps an unexpanded slicer placeholder ({where}){more}: "
        f"{first.firmware_note()}; fix the slicer's custom G-code and slice again")
    return out


def _truncation(ix, slicer: str, head: str, end_byte: int, n_layers: int, layers, warnings) -> list[str]:
    data = ix.data
    last_line = None
    if len(data) and data[-1:] not in (b"\n", b"\r"):
        lo = data.rfind(b"\n") + 1
        tail_line = bytes(data[lo:]).decode("latin-1").strip()
        if tail_line and not tail_line.startswith(";"):
            last_line = tail_line
    signs = hdr.truncation(data, slicer, head, end_byte, last_line, n_layers)
    if signs:
        last = layers[-1]
        warnings.append(f"the file looks truncated ({'; '.join(signs)}): it ends in layer {last.index} at "
                        f"Z {last.z:g}, cut off; copy or export the whole file again before printing it")
    return signs


# ----------------------------------------------------------------------------- helpers (also used by moves.py)

def _nn(v) -> float | None:
    return v if v == v else None


def _features(M):
    line, key, num, sid = M
    sel = np.isin(key, sm.FEATURES)
    return line[sel], sid[sel]


features = _features


def comment_labels(acc) -> None:
    """Object labels given as comments (`; printing object`, Cura `;MESH:`) into acc.labels."""
    for ln, k, v in acc.mk.text:
        if k == sm.K_PRINTING:
            acc.labels["comment"].append((ln, v))
        elif k == sm.K_STOP:
            acc.labels["comment"].append((ln, None))
        elif k == sm.K_MESH:
            acc.labels["mesh"].append((ln, v))


def _outer_width(M, text_markers, feat_lines, code) -> float | None:
    """Median width the slicer states right after its external-perimeter markers."""
    ol = feat_lines[code == 1] if len(code) else feat_lines[:0]
    if not len(ol):
        return None
    line, key, num, sid = M
    ws = np.isin(key, (sm.K_WIDTH, sm.K_LINE_WIDTH))
    wl, wv = line[ws], num[ws]
    tl = [(ln, v) for ln, k, v in text_markers if k == sm.K_TOOL]
    if tl:
        tv = [re.search(r"W([\d.]+)", v) for _, v in tl]
        wl = np.concatenate([wl, [ln for ln, _ in tl]])
        wv = np.concatenate([wv, [float(m.group(1)) if m else np.nan for m in tv]])
        o = np.argsort(wl, kind="stable")
        wl, wv = wl[o], wv[o]
    if not len(wl):
        return None
    j = np.searchsorted(wl, ol)
    ok = j < len(wl)
    j, olk = j[ok], ol[ok]
    near = wl[j] - olk <= 4
    vals = wv[j[near]]
    vals = vals[np.isfinite(vals) & (vals > 0)]
    return round(float(np.median(vals)), 4) if len(vals) else None


def labels(acc):
    """(names, label lines, name id per label (-1: none), objects) from the first label scheme present."""
    src = next((s for s in ("exclude", "m486", "comment", "mesh") if acc.labels[s]), None)
    objects = dict(acc.objects)
    if src is None:
        return [], np.zeros(0, np.int64), np.zeros(0, np.int64), objects
    ev = acc.labels[src]
    names: list[str] = []
    index: dict[str, int] = {}
    ids = []
    for _, nm in ev:
        if nm is not None and src == "m486":
            nm = acc.m486_names.get(nm, f"object {nm}")
        if nm is None or nm.upper() == "NONMESH":
            ids.append(-1)
            continue
        if nm not in index:
            index[nm] = len(names)
            names.append(nm)
        ids.append(index[nm])
    for nm in names:
        objects.setdefault(nm, ObjectDef(nm))
    return names, np.array([ln for ln, _ in ev], np.int64), np.array(ids, np.int64), objects
