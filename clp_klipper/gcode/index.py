"""One pass over a G-code file builds the layer model (`PrintFile`).

    pf = index_file("part.gcode")
    pf.layers[0].loops[0].points      # the first layer's external perimeter, bed mm

How (docs/gcode.md, "How it is fast"): the bytes are scanned in 1 MB chunks of whole
lines with numpy (`scan`); the words of every motion line are parsed vectorised; modal
state (G90/G91, M82/M83, G92, G28) is propagated with cumulative sums and forward fills
per run of constant modes, carried from chunk to chunk; marker comments are matched and
parsed vectorised (`scan_markers`); per-layer figures are segment reductions over the
extruding rows. Only command lines that are neither motion nor comment (M-codes, Klipper
macros) and free-text labels are read in Python. External perimeters are chained from the
marked rows and stitched per layer (`loops`).
"""
from __future__ import annotations

import mmap
import os
import re
from dataclasses import dataclass, field

import numpy as np

from ..errors import GcodeError
from . import arcs as arcmod
from . import loops as loopmod
from . import scan
from . import scan_markers as sm
from .model import Layer, MachineState, ObjectDef, PrintFile
from .timeest import DEFAULT_ACCEL, DEFAULT_SCV, DEFAULT_VMAX, move_times

CHUNK_BYTES = 1 << 20

# row flags
KIND_MASK = 3
KN_NONE, KN_TRAVEL, KN_EXTRUDE, KN_RETRACT = 0, 1, 2, 3
F_ARC, F_ABS_E, F_ABS_XYZ, F_SET, F_HAS_E = 4, 8, 16, 32, 64
KIND_NAMES = ("none", "travel", "extrude", "retract")

PRIMARY_OUTER = {"external perimeter", "outer wall", "wall-outer", "outer perimeter"}
OVERHANG_OUTER = {"overhang perimeter", "overhang wall"}

_NUM = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)")


@dataclass
class _Modes:
    abs_xyz: bool = True
    abs_e: bool = True
    e_declared: bool = False
    fw: bool = False
    fan: float | None = None


@dataclass
class _Limits:
    print_a: float = DEFAULT_ACCEL
    travel_a: float = DEFAULT_ACCEL
    retract_a: float = DEFAULT_ACCEL
    cap_a: float = float("inf")
    vmax: float = DEFAULT_VMAX
    scv: float = DEFAULT_SCV
    set_by_file: bool = False


@dataclass
class _Acc:
    """Everything collected over the chunks."""

    line: list = field(default_factory=list)
    x: list = field(default_factory=list)
    y: list = field(default_factory=list)
    z: list = field(default_factory=list)
    e: list = field(default_factory=list)
    ec: list = field(default_factory=list)
    f: list = field(default_factory=list)
    t: list = field(default_factory=list)
    flags: list = field(default_factory=list)
    arcs: list = field(default_factory=list)          # (row, cx, cy, r, a0, sw, xmin, ymin, xmax, ymax)
    modes: list = field(default_factory=list)         # (line, _Modes snapshot after the line)
    dwell: list = field(default_factory=list)         # (line, seconds)
    mk: sm.Markers = field(default_factory=lambda: sm.Markers())
    labels: dict = field(default_factory=lambda: {"exclude": [], "m486": [], "comment": [], "mesh": []})
    objects: dict = field(default_factory=dict)
    m486_names: dict = field(default_factory=dict)
    hooks: list = field(default_factory=list)         # lines of CAPTURE_LAYER / WIPE_Z
    stats_layers: list = field(default_factory=list)  # (line, n) from SET_PRINT_STATS_INFO CURRENT_LAYER
    uses_fw: bool = False
    n_rows: int = 0


@dataclass
class _Carry:
    x: float = float("nan")
    y: float = float("nan")
    z: float = float("nan")
    e: float = 0.0
    f: float = float("nan")
    modes: _Modes = field(default_factory=_Modes)
    limits: _Limits = field(default_factory=_Limits)
    m486_current: str | None = None


# ----------------------------------------------------------------------------- public

def index_file(path) -> PrintFile:
    """Index a G-code file (memory-mapped, never modified)."""
    path = os.fspath(path)
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise GcodeError(f"cannot read {path}: {exc.strerror}") from None
    with fh:
        size = os.fstat(fh.fileno()).st_size
        if size == 0:
            raise GcodeError("empty file: nothing to index (export the G-code from the slicer again)", path=path)
        try:
            data = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError):  # not mappable (a pipe, some network file systems)
            data = fh.read()
    return index_bytes(data, path)


def index_bytes(data, path: str | None = None) -> PrintFile:
    """Index G-code held in memory (bytes, memoryview or mmap)."""
    if isinstance(data, str):
        data = data.encode()
    elif not hasattr(data, "find"):   # a memoryview: the scanner searches with find/rfind
        data = bytes(data)
    try:
        return _Indexer(data, path).run()
    except GcodeError as exc:
        if path and exc.path is None:
            raise GcodeError(str(exc).split(": ", 1)[1] if exc.line else str(exc), exc.line, path) from None
        raise


# ----------------------------------------------------------------------------- indexer

class _Indexer:
    def __init__(self, data, path, initial_abs_e: bool = True, dtype=np.float32):
        self.data = data
        self.path = path
        self.arr = scan.as_array(data)
        self.acc = _Acc()
        self.carry = _Carry()
        self.initial_abs_e = initial_abs_e
        self.fdt = dtype
        self.initial_modes = _Modes(abs_e=initial_abs_e)
        self.carry.modes = self.initial_modes

    # ---- checks
    def _refuse_non_gcode(self):
        arr = self.arr
        if len(arr) == 0 or (not bytes(self.data[: min(len(arr), 1 << 16)]).strip()
                             and not re.search(rb"\S", self.data)):
            raise GcodeError("empty file: nothing to index (export the G-code from the slicer again)")
        head = bytes(self.data[:4096])
        if head.startswith(b"GCDE"):
            raise GcodeError("binary G-code (.bgcode) is not supported: export plain-text G-code "
                             "(PrusaSlicer: Printer Settings > General > Binary G-code off)")
        if b"\x00" in head or _binary_share(head) > 0.1:
            raise GcodeError("not a text G-code file (binary data): give the .gcode the slicer wrote")

    # ---- main
    def run(self) -> PrintFile:
        self.run_only()
        return _finish(self)

    def run_only(self, check: bool = True) -> None:
        if check:
            self._refuse_non_gcode()
        arr = self.arr
        n = len(arr)
        # global line table (uint32 offsets when the file allows)
        starts_all = []
        line_base = 0
        lo = 0
        while lo < n:
            hi = min(n, lo + CHUNK_BYTES)
            if hi < n:
                # chunks end at a newline (a line longer than a chunk makes a longer chunk)
                nl = self.data.rfind(b"\n", lo, hi)
                if nl < lo:
                    nl = self.data.find(b"\n", hi)
                    if nl < 0:
                        nl = n - 1
                hi = nl + 1
            lines_starts = self._chunk(lo, hi, line_base)
            starts_all.append(lines_starts.astype(np.uint32 if n < 2**32 else np.int64))
            line_base += len(lines_starts)
            lo = hi
        self.starts = np.concatenate(starts_all) if starts_all else np.zeros(0, np.int64)
        self.n_lines = line_base

    # ---- one chunk of whole lines: bytes lo..hi
    def _chunk(self, lo: int, hi: int, line_base: int) -> np.ndarray:
        arr = self.arr
        seg = arr[lo:hi]
        lt = scan.line_table(seg)
        starts = lt.starts + lo
        ends = lt.ends + lo
        lines = scan.Lines(starts, ends)
        kinds = scan.classify(arr, starts, ends)
        row_li, g, cols, named = scan.parse_words(arr, lines, 0, len(starts), kinds, line_no0=line_base + 1)
        row_line = row_li + line_base
        self._chunk_modes = self.carry.modes
        self._chunk_limits = self.carry.limits
        # marker comments (widths are read from the first chunk only: they repeat)
        self.acc.mk.add_chunk(self.arr, self.data, kinds, starts, line_base, lo, hi, with_widths=lo == 0)
        # command lines that are neither motion nor comment: in Python, in order
        other = np.flatnonzero(kinds.kind == scan.K_OTHER)
        mode_ev, lim_ev = self._others(other, kinds, line_base)
        self._rows(row_line, g, cols, named, mode_ev, lim_ev)
        return starts

    def _others(self, other, kinds, line_base):
        """Parse the command lines one by one; returns the mode and limit events of this chunk."""
        acc, carry = self.acc, self.carry
        data = self.data
        modes, lim = carry.modes, carry.limits
        mode_ev: list = []
        lim_ev: list = []
        cs, ce = kinds.cs, kinds.ce
        for i in other.tolist():
            raw = bytes(data[cs[i]:ce[i]])
            text = raw.decode("latin-1").strip()
            if not text:
                continue
            ln = i + line_base
            parts = text.split()
            cmd = parts[0].upper()
            c0 = cmd[0]
            if c0 == "G":
                if cmd in ("G90", "G91"):
                    modes = _Modes(cmd == "G90", cmd == "G90", True, modes.fw, modes.fan)
                    mode_ev.append((ln, modes))
                elif cmd in ("G10", "G11") and not any(p[:1].upper() in "PLRS" for p in parts[1:]):
                    acc.uses_fw = True
                    modes = _Modes(modes.abs_xyz, modes.abs_e, modes.e_declared, cmd == "G10", modes.fan)
                    mode_ev.append((ln, modes))
                elif cmd in ("G4", "G04"):
                    w = _words(parts, ln)
                    acc.dwell.append((ln, w.get("P", 0.0) / 1000.0 + w.get("S", 0.0)))
            elif c0 == "M":
                if cmd in ("M82", "M83"):
                    modes = _Modes(modes.abs_xyz, cmd == "M82", True, modes.fw, modes.fan)
                    mode_ev.append((ln, modes))
                elif cmd == "M106":
                    w = _words(parts, ln)
                    if "P" in w and w["P"] != 0:
                        continue  # another fan
                    modes = _Modes(modes.abs_xyz, modes.abs_e, modes.e_declared, modes.fw, w.get("S", 255.0))
                    mode_ev.append((ln, modes))
                elif cmd == "M107":
                    if any(p.upper().startswith("P") and p[1:] not in ("", "0") for p in parts[1:]):
                        continue
                    modes = _Modes(modes.abs_xyz, modes.abs_e, modes.e_declared, modes.fw, 0.0)
                    mode_ev.append((ln, modes))
                elif cmd in ("M204", "M201", "M203"):
                    lim = _limits_mcode(lim, cmd, _words(parts, ln))
                    lim_ev.append((ln, lim))
                elif cmd == "M486":
                    self._m486(text, ln)
            elif cmd == "SET_VELOCITY_LIMIT":
                lim = _limits_klipper(lim, parts)
                lim_ev.append((ln, lim))
            elif cmd.startswith("EXCLUDE_OBJECT"):
                self._exclude(cmd, text, ln)
            elif cmd in ("CAPTURE_LAYER", "WIPE_Z"):
                acc.hooks.append(ln)
            elif cmd == "SET_PRINT_STATS_INFO":
                m = re.search(r"CURRENT_LAYER=(\d+)", text, re.I)
                if m:
                    acc.stats_layers.append((ln, int(m.group(1))))
        carry.modes, carry.limits = modes, lim
        acc.modes.extend(mode_ev)
        return mode_ev, lim_ev

    def _m486(self, text, ln):
        acc, carry = self.acc, self.carry
        m = re.search(r"\bA\"?([^\"]*)\"?", text[4:]) if "A" in text[4:].upper() else None
        s = re.search(r"\bS(-?\d+)", text, re.I)
        if s:
            k = int(s.group(1))
            carry.m486_current = None if k < 0 else str(k)
            if m and carry.m486_current is not None:
                acc.m486_names[carry.m486_current] = m.group(1).strip()
            acc.labels["m486"].append((ln, carry.m486_current))
        elif m and carry.m486_current is not None:
            acc.m486_names[carry.m486_current] = m.group(1).strip()

    def _exclude(self, cmd, text, ln):
        acc = self.acc
        m = re.search(r"NAME=(\"[^\"]*\"|\S+)", text, re.I)
        name = m.group(1).strip('"') if m else None
        if cmd == "EXCLUDE_OBJECT_DEFINE" and name:
            c = re.search(r"CENTER=([-\d.]+),([-\d.]+)", text, re.I)
            poly = None
            pm = re.search(r"POLYGON=(\[\[.*?\]\])", text, re.I)
            if pm:
                nums = [float(v) for v in _NUM.findall(pm.group(1))]
                if len(nums) >= 6 and len(nums) % 2 == 0:
                    poly = np.array(nums).reshape(-1, 2)
            acc.objects[name] = ObjectDef(name, (float(c.group(1)), float(c.group(2))) if c else None, poly)
        elif cmd == "EXCLUDE_OBJECT_START":
            acc.labels["exclude"].append((ln, name))
        elif cmd == "EXCLUDE_OBJECT_END":
            acc.labels["exclude"].append((ln, None))

    # ---- motion rows of one chunk: modal state, kinds, arcs, times
    def _rows(self, row_line, g, cols, named, mode_ev, lim_ev):
        acc, carry = self.acc, self.carry
        n = len(row_line)
        if n == 0:
            return
        # modes per row (events of this chunk, else the carried state before it)
        m0 = self._chunk_modes
        if mode_ev:
            ev_line = np.array([ln for ln, _ in mode_ev])
            k = np.searchsorted(ev_line, row_line) - 1
            axyz_ev = np.array([m.abs_xyz for _, m in mode_ev])
            ae_ev = np.array([m.abs_e for _, m in mode_ev])
            abs_xyz = np.where(k >= 0, axyz_ev[np.maximum(k, 0)], m0.abs_xyz)
            abs_e = np.where(k >= 0, ae_ev[np.maximum(k, 0)], m0.abs_e)
        else:
            abs_xyz = np.full(n, m0.abs_xyz)
            abs_e = np.full(n, m0.abs_e)
        is_set = (g == 92) | (g == 28)
        set_pos = np.flatnonzero(is_set)           # G92/G28 rows: few
        motion = ~is_set
        coords = []
        inits = (carry.x, carry.y, carry.z, carry.e)
        if len(set_pos):
            gs = g[set_pos]
            nm = named[:, set_pos]
            bare92 = (gs == 92) & ~nm[[scan.CX, scan.CY, scan.CZ, scan.CE]].any(axis=0)
            bare28 = (gs == 28) & ~nm[[scan.CX, scan.CY, scan.CZ]].any(axis=0)
        for ai, col in enumerate((scan.CX, scan.CY, scan.CZ, scan.CE)):
            vals = cols[col]
            mode = abs_e if col == scan.CE else abs_xyz
            sv = None
            if len(set_pos):
                # the value each set row gives this axis (NaN: the row leaves it alone)
                v = np.nan_to_num(vals[set_pos])
                if col == scan.CE:
                    hit = ((gs == 92) & nm[col]) | bare92
                else:
                    v = np.where(gs == 28, 0.0, v)
                    hit = nm[col] | bare92 | bare28
                sv = np.where(hit, v, np.nan)
            coords.append(_axis(vals, set_pos, sv, mode, inits[ai]))
        X, Y, Z, E = coords
        F = _ffill(cols[scan.CF], carry.f)
        pX = np.concatenate([[carry.x], X[:-1]])
        pY = np.concatenate([[carry.y], Y[:-1]])
        pZ = np.concatenate([[carry.z], Z[:-1]])
        pE = np.concatenate([[carry.e], E[:-1]])
        dx, dy, dz, de = X - pX, Y - pY, Z - pZ, E - pE
        if len(set_pos):
            for d in (dx, dy, dz, de):
                d[set_pos] = 0.0
        # NaN only before the file first sets an axis (a prefix of the file)
        for d in (dx, dy, dz):
            if np.isnan(d[0]) or np.isnan(d[-1]):
                np.nan_to_num(d, copy=False)
        if np.isnan(de[0]) or np.isnan(de[-1]):
            np.nan_to_num(de, copy=False)
        dist = np.sqrt(dx * dx + dy * dy + dz * dz)
        isarc = motion & ((g == 2) | (g == 3))
        flags = np.zeros(n, np.uint8)
        if np.any(isarc):
            ai = np.flatnonzero(isarc)
            x0, y0, x1, y1 = pX[ai], pY[ai], X[ai], Y[ai]
            cw = g[ai] == 2
            cx, cy = arcmod.centres(x0, y0, x1, y1, cols[scan.CI, ai], cols[scan.CJ, ai], cols[scan.CR, ai], cw)
            a0, sw, rad = arcmod.sweeps(x0, y0, x1, y1, cx, cy, cw, cols[scan.CP, ai])
            dist[ai] = arcmod.lengths(sw, rad, dz[ai])
            bx = arcmod.extremes(cx, cy, rad, a0, sw)
            base = acc.n_rows
            acc.arcs.append(np.column_stack([ai + base, cx, cy, rad, a0, sw, *bx]))
            flags[ai] |= F_ARC
        dxy_or_arc = (np.hypot(dx, dy) > 1e-9) | isarc
        ext = motion & (de > 1e-12) & dxy_or_arc
        ret = motion & (np.abs(de) > 1e-12) & ~ext
        # a move from an unknown position (before the first X/Y) is a travel of unknown length
        found = (np.isnan(pX) & ~np.isnan(X)) | (np.isnan(pY) & ~np.isnan(Y)) | (np.isnan(pZ) & ~np.isnan(Z))
        trav = motion & ~ext & ~ret & ((dist > 1e-9) | found)
        flags[trav] |= KN_TRAVEL
        flags[ext] |= KN_EXTRUDE
        flags[ret] |= KN_RETRACT
        flags[abs_e] |= F_ABS_E
        flags[abs_xyz] |= F_ABS_XYZ
        flags[is_set] |= F_SET
        flags[named[scan.CE] & motion] |= F_HAS_E
        # limits per row
        l0 = self._chunk_limits
        if lim_ev:
            ev_line = np.array([ln for ln, _ in lim_ev])
            k = np.searchsorted(ev_line, row_line) - 1
            table = [l0] + [lm for _, lm in lim_ev]
            kk = k + 1
            pa = np.array([min(lm.print_a, lm.cap_a) for lm in table])[kk]
            ta = np.array([min(lm.travel_a, lm.cap_a) for lm in table])[kk]
            ra = np.array([min(lm.retract_a, lm.cap_a) for lm in table])[kk]
            vmax = np.array([lm.vmax for lm in table])[kk]
            scv = np.array([lm.scv for lm in table])[kk]
        else:
            pa = min(l0.print_a, l0.cap_a)
            ta = min(l0.travel_a, l0.cap_a)
            ra = min(l0.retract_a, l0.cap_a)
            vmax, scv = l0.vmax, l0.scv
        # acceleration by kind (arithmetic blend: masked selects are slow)
        eonly = ret & (dist <= 1e-9)
        accel = ta + (np.asarray(pa) - ta) * ext + (np.asarray(ra) - ta) * eonly
        t = move_times(dx, dy, dz, dist, de, F, accel, vmax, scv)
        acc.line.append(row_line.astype(np.int32))
        acc.x.append(X.astype(self.fdt))
        acc.y.append(Y.astype(self.fdt))
        acc.z.append(Z.astype(self.fdt))
        acc.e.append(de.astype(np.float32))
        acc.ec.append(E)
        acc.f.append(F.astype(np.float32))
        acc.t.append(t.astype(np.float32))
        acc.flags.append(flags)
        acc.n_rows += n
        carry.x, carry.y, carry.z, carry.e, carry.f = float(X[-1]), float(Y[-1]), float(Z[-1]), float(E[-1]), float(F[-1])


# ----------------------------------------------------------------------------- helpers

def _binary_share(b: bytes) -> float:
    if not b:
        return 0.0
    bad = sum(1 for c in b if c < 9 or 13 < c < 32)
    return bad / len(b)


def _words(parts, ln) -> dict:
    out = {}
    for p in parts[1:]:
        if len(p) < 2 or not p[0].isalpha():
            continue
        try:
            out[p[0].upper()] = float(p[1:])
        except ValueError:
            if p[1:2] in "-+.0123456789":
                raise GcodeError(f"malformed number in {' '.join(parts)!r}", line=ln + 1) from None
    return out


def _limits_mcode(lim: _Limits, cmd: str, w: dict) -> _Limits:
    d = dict(lim.__dict__)
    d["set_by_file"] = True
    if cmd == "M204":
        if "S" in w:
            d["print_a"] = d["travel_a"] = w["S"]
        if "P" in w:
            d["print_a"] = w["P"]
        if "T" in w:
            d["travel_a"] = w["T"]
        if "R" in w:
            d["retract_a"] = w["R"]
    elif cmd == "M201":
        xy = [w[k] for k in ("X", "Y") if k in w and w[k] > 0]
        if xy:
            d["cap_a"] = min(xy)
    elif cmd == "M203":
        xy = [w[k] for k in ("X", "Y") if k in w and w[k] > 0]
        if xy:
            d["vmax"] = min(xy)
    return _Limits(**d)


def _limits_klipper(lim: _Limits, parts) -> _Limits:
    d = dict(lim.__dict__)
    d["set_by_file"] = True
    for p in parts[1:]:
        k, _, v = p.partition("=")
        try:
            val = float(v)
        except ValueError:
            continue
        k = k.upper()
        if k == "ACCEL":
            d["print_a"] = d["travel_a"] = d["retract_a"] = val
        elif k == "VELOCITY":
            d["vmax"] = val
        elif k == "SQUARE_CORNER_VELOCITY":
            d["scv"] = val
    return _Limits(**d)


def _ffill(v: np.ndarray, init: float) -> np.ndarray:
    """Forward fill of NaN gaps; `init` before the first value (no masked ops: they are slow)."""
    ok = v == v
    if ok.all():
        return v.copy()
    idx = np.arange(len(v))
    idx[~ok] = 0
    np.maximum.accumulate(idx, out=idx)
    out = v[idx]
    first = int(ok.argmax()) if ok.any() else len(v)
    out[:first] = init
    return out


def _axis(vals, set_pos, set_val, absolute, init):
    """Coordinate of one axis after each row, runs of absolute and relative mode alike.

    vals: the axis word of each row (NaN: absent). set_pos/set_val: the G92/G28 rows and the
    value each gives this axis (NaN: it leaves the axis alone); set_val None when none.
    """
    n = len(vals)
    if set_val is not None and not len(set_pos):
        set_val = None
    if absolute.all() and set_val is None:
        return _ffill(vals, init)
    out = np.empty(n)
    change = np.flatnonzero(absolute[1:] != absolute[:-1]) + 1
    bounds = [0, *change.tolist(), n]
    cur = init
    for a, b in zip(bounds[:-1], bounds[1:]):
        v = vals[a:b]
        sp = sv = None
        if set_val is not None:
            i0, i1 = np.searchsorted(set_pos, [a, b])
            if i1 > i0:
                sp, sv = set_pos[i0:i1] - a, set_val[i0:i1]
        if absolute[a]:
            if sp is None:
                out[a:b] = _ffill(v, cur)
            else:
                w = v.copy()
                w[sp] = sv                      # a set row moves nothing; it names the coordinate
                out[a:b] = _ffill(w, cur)
        else:
            d = v.copy()
            d[~(d == d)] = 0.0
            if sp is None:
                out[a:b] = cur + np.cumsum(d)
            else:
                d[sp] = 0.0
                c = np.cumsum(d)
                off = np.full(b - a, np.nan)
                ok = sv == sv
                off[sp[ok]] = sv[ok] - c[sp[ok]]
                out[a:b] = c + _ffill(off, cur)
        cur = out[b - 1]
    return out


# ----------------------------------------------------------------------------- second half

_SLICERS = [
    (re.compile(r"generated by (PrusaSlicer|SuperSlicer|OrcaSlicer|Slic3r[\w-]*|Creality_Print|Creality Print)[ V]*([\w.+\-]*)"), None),
    (re.compile(r"; (BambuStudio) ([\d.]+)"), "bambu"),
    (re.compile(r"Generated with (Cura)_SteamEngine ([\w.\-]+)"), "cura"),
    (re.compile(r"Sliced by (ideaMaker) ([\w.]+)"), "cura"),
    (re.compile(r"(Simplify3D)\(R\) Version ([\w.]+)"), "simplify3d"),
    (re.compile(r"(KISSlicer|Kiri:Moto|IceSL)[ \w]*?([\d.]*)"), "generic"),
]
_DIALECT = {"PrusaSlicer": "prusaslicer", "SuperSlicer": "prusaslicer", "OrcaSlicer": "orca",
            "Creality_Print": "orca", "Creality Print": "orca"}
def _slicer(head: str) -> tuple[str, str]:
    for pat, dialect in _SLICERS:
        m = pat.search(head)
        if m:
            name = m.group(1)
            ver = m.group(2) or ""
            if name.startswith("Slic3r"):
                dialect = "slic3r"
            label = name.replace("_", " ") if name.startswith("Creality") else name
            if name == "BambuStudio":
                label = "Bambu Studio"
            return (f"{label} {ver}".strip(), dialect or _DIALECT.get(name, "generic"))
    return "unknown", "generic"


def _hfloat(text: str, *pats: str) -> float | None:
    for p in pats:
        m = re.search(p, text, re.M)
        if m:
            try:
                return float(m.group(1))
            except ValueError:
                continue
    return None


def _finish(ix: _Indexer) -> PrintFile:
    acc = ix.acc
    data = ix.data
    warnings: list[str] = []
    if acc.n_rows == 0 or not any(np.any((f & KIND_MASK) != KN_NONE) for f in acc.flags):
        raise GcodeError("no G0/G1/G2/G3 moves: this is not a G-code file (give the slicer's .gcode output)")
    cat = np.concatenate
    line = cat(acc.line); acc.line = None
    x = cat(acc.x); acc.x = None
    y = cat(acc.y); acc.y = None
    z = cat(acc.z); acc.z = None
    e = cat(acc.e); acc.e = None
    ec = cat(acc.ec); acc.ec = None
    f = cat(acc.f); acc.f = None
    t = cat(acc.t); acc.t = None
    flags = cat(acc.flags); acc.flags = None
    arcs = cat(acc.arcs) if acc.arcs else np.zeros((0, 10))
    kind = flags & KIND_MASK
    ext = kind == KN_EXTRUDE
    ln_total = ix.n_lines

    head = bytes(data[: 1 << 16]).decode("latin-1")
    tail = bytes(data[max(0, len(data) - (1 << 18)):]).decode("latin-1")
    text = head + "\n" + tail
    slicer, dialect = _slicer(head)
    if slicer == "unknown":
        slicer, dialect = _slicer(tail)

    # E mode never declared: guess from the E words (relative files look non-monotonic)
    declared = any(True for _ in acc.modes if _[1].e_declared)
    if not declared and ix.initial_abs_e:
        # read as absolute, a relative file's E words often stand still or go back; an
        # absolute file's only do so at its retractions
        emv = (flags & F_HAS_E) != 0
        n_e = int(np.count_nonzero(emv))
        back = int(np.count_nonzero(emv & (e <= 1e-12)))
        if n_e > 20 and back > 0.25 * n_e:
            redo = _Indexer(data, ix.path, initial_abs_e=False)
            redo.run_only()
            pf = _finish(redo)
            pf.warnings.insert(0, "the file never sets M82/M83: its E values read as relative extrusion")
            return pf
    if not declared and ix.initial_abs_e:
        warnings.append("the file never sets M82/M83: E taken as absolute (the firmware default)")

    M = acc.mk.finish()
    layers_def = _marker_layers(acc, M, dialect, line, ext, z)
    if not layers_def:
        vase_hint = _vase_header(text)
        layers_def = _z_layers(line, z, ext, flags, vase_hint)
        if layers_def:
            warnings.append("no layer markers: layers taken from the Z levels that carry extrusion")
    if not layers_def:
        raise GcodeError("no extruding moves: nothing is printed in this file")
    Ls = np.array([d[0] for d in layers_def], np.int64)
    last_end = _last_end(layers_def, line, ext, acc.hooks)
    Le = np.append(Ls[1:] - 1, last_end)
    nL = len(Ls)
    # layers are contiguous line ranges, hence contiguous row ranges [rb, re_)
    rb = np.searchsorted(line, Ls.astype(line.dtype))
    re_ = np.searchsorted(line, Le.astype(line.dtype), "right")
    r0, r1 = int(rb[0]), int(re_[-1])
    mode_lines = np.array([m[0] for m in acc.modes], np.int64)
    # machine state before each layer and after it, all boundaries at once
    qs = np.concatenate([Ls - 1, Le]).astype(np.int64)
    rr = np.searchsorted(line, qs.astype(line.dtype), "right") - 1
    kk = np.searchsorted(mode_lines, qs, "right") - 1
    xs, ys, zs = x[np.maximum(rr, 0)].astype(np.float64), y[np.maximum(rr, 0)].astype(np.float64), z[np.maximum(rr, 0)].astype(np.float64)
    es, fs = ec[np.maximum(rr, 0)], f[np.maximum(rr, 0)].astype(np.float64)
    xs, ys, zs, es, fs = (np.round(xs, 4).tolist(), np.round(ys, 4).tolist(), np.round(zs, 4).tolist(),
                          np.round(es, 6).tolist(), np.round(fs, 3).tolist())
    del ec
    ei = np.flatnonzero(ext[r0:r1]) + r0            # the extruding rows inside layers
    le = (np.searchsorted(rb, ei, "right") - 1).astype(np.int32)
    extrusion = np.bincount(le, weights=e[ei], minlength=nL)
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
        for col, (arr_, red, ac) in enumerate(((x, np.fmin, 6), (y, np.fmin, 7), (x, np.fmax, 8), (y, np.fmax, 9))):
            v = red(arr_[ei], arr_[eprev])
            if arc_pos is not None and len(arc_pos):
                v[arc_pos] = red(v[arc_pos], arc_ext[:, ac].astype(v.dtype))
            bbox[gl, col] = red.reduceat(v, gs)
            del v
        fe = f[ei]
        fr[gl, 0] = np.fmin.reduceat(fe, gs)
        fr[gl, 1] = np.fmax.reduceat(fe, gs)
        del fe, eprev
    del f
    times = np.add.reduceat(t, rb, dtype=np.float64) if len(t) else np.zeros(nL)
    times[re_ <= rb] = 0.0
    # reduceat sums rb[k]..rb[k+1]; the last layer stops at its own end
    tail_t = float(t[r1:].sum(dtype=np.float64)) if r1 < len(t) else 0.0
    times[-1] -= tail_t
    total_time = float(t.sum(dtype=np.float64))
    del t
    if acc.dwell:
        dl = np.array([d[0] for d in acc.dwell])
        ds = np.array([d[1] for d in acc.dwell])
        total_time += float(ds.sum())
        dk = np.searchsorted(Ls, dl, "right") - 1
        ok = (dk >= 0) & (dl <= last_end)
        times += np.bincount(dk[ok], weights=ds[ok], minlength=nL)

    # object labels (comment forms)
    _comment_labels(acc)
    names, lab_lines, lab_ids, objects = _labels(acc)
    obj_ext = None                                   # object of each extruding row in ei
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

    # widths and header facts
    nozzle = _hfloat(text, r"^; nozzle_diameter = ([\d.]+)", r"^;EXTRUDER_TRAIN\.0\.NOZZLE\.DIAMETER:([\d.]+)",
                     r"^;\s+extruderDiameter,([\d.]+)", r"^; nozzle_diameter: ([\d.]+)") or 0.4
    fil = _hfloat(text, r"^; filament_diameter = ([\d.]+)", r"^; filament_diameter: ([\d.]+)",
                  r"^;\s+filamentDiameters,([\d.]+)", r"^;Filament Diameter #1: ([\d.]+)",
                  r"material_diameter = ([\d.]+)") or 1.75
    feat_lines, feat_sid = _features(M)
    strings = acc.mk.strings
    str_code = np.array([1 if nm in PRIMARY_OUTER else 2 if nm in OVERHANG_OUTER else 0 for nm in strings] or [0], np.int8)
    code = str_code[feat_sid] if len(feat_sid) else np.zeros(0, np.int8)
    lw = _outer_width(M, acc.mk.text, feat_lines, code) or _hfloat(
        text, r"^; external perimeters extrusion width = ([\d.]+)mm", r"^; external_perimeter_extrusion_width = ([\d.]+)$",
        r"^; outer_wall_line_width = ([\d.]+)", r"^; line_width = ([\d.]+)")
    bed = _bed(text)
    vase = _vase_header(text)
    n_ext = int(np.count_nonzero(ext))
    if not vase and n_ext > 50:
        ez = ei[ei > 0]
        dzr = np.abs(z[ez] - z[ez - 1])
        vase = bool(np.count_nonzero(dzr > 1e-5) > 0.3 * n_ext)
        del ez, dzr
    del z
    ae = (flags[ei] & F_ABS_E) != 0
    e_mode = "absolute" if ae.all() else "relative" if not ae.any() else "mixed"
    del ae

    # feature per extruding row (for loops and layer_moves)
    lwu = lw or 1.125 * nozzle
    if len(feat_lines) and np.any(code == 1):
        k = np.searchsorted(feat_lines, line[ei], "right") - 1
        fc = code[np.maximum(k, 0)]
        fc[k < 0] = 0
        del k
        sel = fc > 0
        loops = loopmod.marked_loops(x, y, e, kind, flags, ei[sel], le[sel], fc[sel], arcs,
                                     None if obj_ext is None else obj_ext[sel], names, nL, lwu)
    else:
        loops = loopmod.geometry_loops(x, y, e, kind, flags, ei, le, arcs, obj_ext, names, nL, lwu)
        if nL:
            warnings.append("no external-perimeter markers: outer loops derived from geometry")
    del x, y, e, kind, flags, ei, le

    # machine state at layer boundaries

    nan = float("nan")

    def state(q: int) -> MachineState:
        md = acc.modes[kk[q]][1] if kk[q] >= 0 else ix.initial_modes
        if rr[q] < 0:
            return MachineState(e=0.0, absolute_xyz=md.abs_xyz, absolute_e=md.abs_e, e_mode_declared=md.e_declared,
                                fw_retracted=md.fw, fan=md.fan)
        return MachineState(_nn(xs[q]), _nn(ys[q]), _nn(zs[q]), es[q], _nn(fs[q]),
                            md.abs_xyz, md.abs_e, md.e_declared, md.fw, md.fan)

    starts = ix.starts
    nbytes = len(data)
    b0s = starts[Ls].astype(np.int64).tolist()
    nxt = Le + 1
    b1s = np.where(nxt < ln_total, starts[np.minimum(nxt, ln_total - 1)].astype(np.int64), nbytes).tolist()
    fis = (np.searchsorted(feat_lines, Ls, "right") - 1).tolist() if len(feat_lines) else [-1] * nL
    ois = (np.searchsorted(lab_lines, Ls, "right") - 1).tolist() if len(lab_lines) else [-1] * nL
    bbr = np.round(bbox, 4).tolist()
    bbok = np.isfinite(bbox).all(axis=1).tolist()
    frr = np.round(fr, 3).tolist()
    frok = np.isfinite(fr).all(axis=1).tolist()
    exr = np.round(extrusion, 5).tolist()
    tmr = np.round(times, 3).tolist()
    Lel = Le.tolist()
    layers: list[Layer] = []
    prev_z = 0.0
    feat_at_start, obj_at_start = [], []
    for k, (L, zk, hk, sl) in enumerate(layers_def):
        E_ = Lel[k]
        h = hk if hk is not None else (zk - prev_z if k else zk)
        layers.append(Layer(
            index=k + 1, z=round(zk, 4), height=round(h, 4), line_start=L + 1, line_end=E_ + 1,
            byte_start=b0s[k], byte_end=b1s[k], extrusion_mm=exr[k], bbox=tuple(bbr[k]) if bbok[k] else None,
            objects=layer_objs[k], loops=loops[k], time_s=tmr[k],
            start_state=state(k), end_state=state(nL + k), slicer_layer=sl,
            feedrates=tuple(frr[k]) if frok[k] else None))
        prev_z = zk
        feat_at_start.append(strings[feat_sid[fis[k]]] if fis[k] >= 0 else None)
        oi = ois[k]
        obj_at_start.append(names[lab_ids[oi]] if oi >= 0 and lab_ids[oi] >= 0 else None)
    for lay in layers:
        for lp in lay.loops:
            if not lp.closed:
                warnings.append(f"layer {lay.index}: an external perimeter could not be stitched shut")
                break
    prepared = bool(acc.hooks) or "; clp-klipper prepared" in head
    pf = PrintFile(path=ix.path, data=data, slicer=slicer, dialect=dialect, e_mode=e_mode, layers=layers,
                   total_time_s=round(total_time, 2), line_count=ln_total, objects=objects,
                   uses_arcs=bool(len(arcs)), uses_fw_retract=acc.uses_fw, vase_mode=vase,
                   nozzle_diameter=nozzle, filament_diameter=fil, line_width=lw, bed=bed,
                   prepared=prepared, warnings=warnings)
    pf._clp_aux = {"feature_at_start": feat_at_start, "object_at_start": obj_at_start,
                   "outer_features": sorted(PRIMARY_OUTER | OVERHANG_OUTER)}
    return pf


def _nn(v):
    return v if v == v else None


def _features(M):
    line, key, num, sid = M
    sel = np.isin(key, sm.FEATURES)
    return line[sel], sid[sel]


def _comment_labels(acc: _Acc) -> None:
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


def _bed(text: str):
    m = re.search(r"^; (?:bed_shape|printable_area) = ([-\d.x,]+)", text, re.M)
    if not m:
        return None
    try:
        pts = np.array([[float(a) for a in p.split("x")] for p in m.group(1).split(",")])
        return (float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max()))
    except ValueError:
        return None


def _vase_header(text: str) -> bool:
    return bool(re.search(r"^; (?:spiral_vase|spiral_mode) = 1|magic_spiralize = True|spiralVaseMode,1", text, re.M))


_LAYER_KEY = {"prusaslicer": sm.K_LAYER_CHANGE, "orca": sm.K_LAYER_CHANGE, "bambu": sm.K_CHANGE_LAYER,
              "cura": sm.K_LAYER_N, "simplify3d": sm.K_S3D_LAYER}
_LAYER_ORDER = (sm.K_LAYER_CHANGE, sm.K_CHANGE_LAYER, sm.K_LAYER_N, sm.K_S3D_LAYER, sm.K_NEXT_LAYER)


def _marker_layers(acc: _Acc, M, dialect: str, line, ext, z):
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


def _z_layers(line, z, ext, flags, vase_hint):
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


def _last_end(layers_def, line, ext, hooks) -> int:
    L = layers_def[-1][0]
    el = line[ext]
    last = int(el[-1]) if len(el) else L
    later = [h for h in hooks if h > last]
    if later:
        # clp prepare's hooks after the last layer belong to it
        last = max(last, max(later[:2]))
    return max(last, L)


def _labels(acc: _Acc):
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
