"""One pass over a G-code file builds the layer model (`PrintFile`).

    pf = index_file("part.gcode")
    pf.layers[0].loops[0].points      # the first layer's external perimeter, bed mm

How (docs/gcode.md, "How it is fast"): the bytes are scanned in 1 MB chunks of whole
lines with numpy (`scan`); the words of every motion line are parsed vectorised; modal
state (G90/G91, M82/M83, G92, G28) is propagated with cumulative sums and forward fills
per run of constant modes, carried from chunk to chunk (what G90/G91/M82/M83 do is the
flavour table of `gcode.machine`, `INDEX_FLAVOUR`: Marlin 2's); marker comments are matched and
parsed vectorised (`scan_markers`); per-layer figures are segment reductions over the
extruding rows. Only command lines that are neither motion nor comment (M-codes, Klipper
macros) and free-text labels are read in Python. External perimeters are chained from the
marked rows and stitched per layer (`loops`).
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field

import numpy as np

from ..errors import GcodeError
from . import arcs as arcmod
from . import scan
from . import scan_markers as sm
from .assemble import (F_ABS_E, F_ABS_XYZ, F_ARC, F_HAS_E, F_SET, KIND_MASK, KN_EXTRUDE, KN_NONE,  # noqa: F401
                       KN_RETRACT, KN_TRAVEL, OVERHANG_OUTER, PRIMARY_OUTER, finish)
from .machine import FW_RETRACT_NOT_WITH, INDEX_FLAVOUR, Flavour
from .model import ObjectDef, PrintFile
from .source import read_gcode
from .timeest import DEFAULT_ACCEL, DEFAULT_SCV, DEFAULT_VMAX, move_times

CHUNK_BYTES = 1 << 20

KIND_NAMES = ("none", "travel", "extrude", "retract")
_PLACEHOLDER = re.compile(r"\s([A-Za-z])[{\[<]")

_NUM = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)")


@dataclass
class Modes:
    """The modal state the indexer carries: G90/G91, M82/M83 (declared or not), G10/G11, the fan."""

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
    modes: list = field(default_factory=list)         # (line, Modes snapshot after the line)
    dwell: list = field(default_factory=list)         # (line, seconds)
    mk: sm.Markers = field(default_factory=lambda: sm.Markers())
    labels: dict = field(default_factory=lambda: {"exclude": [], "m486": [], "comment": [], "mesh": []})
    objects: dict = field(default_factory=dict)
    m486_names: dict = field(default_factory=dict)
    hooks: list = field(default_factory=list)         # lines of CAPTURE_LAYER / WIPE_Z
    placeholders: list = field(default_factory=list)  # (line number, letter, text) of unexpanded placeholders
    dropped: int = 0                                  # layer markers over no extrusion (joined to the layer before)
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
    modes: Modes = field(default_factory=Modes)
    limits: _Limits = field(default_factory=_Limits)
    m486_current: str | None = None


# ----------------------------------------------------------------------------- public

def index_file(path) -> PrintFile:
    """Index a G-code file, plain (memory-mapped, never modified) or gzip-compressed (.gcode.gz)."""
    path = os.fspath(path)
    return index_bytes(read_gcode(path), path)


def index_bytes(data, path: str | None = None) -> PrintFile:
    """Index G-code held in memory (bytes, memoryview or mmap)."""
    if isinstance(data, str):
        data = data.encode()
    elif not hasattr(data, "find"):   # a memoryview: the scanner searches with find/rfind
        data = bytes(data)
    try:
        return Indexer(data, path).run()
    except GcodeError as exc:
        if path and exc.path is None:
            raise GcodeError(str(exc).split(": ", 1)[1] if exc.line else str(exc), exc.line, path) from None
        raise


# ----------------------------------------------------------------------------- indexer

class Indexer:
    """The first pass: chunks of whole lines into the row table (`run_only`); `run` adds the layer model.

    `moves.layer_moves` runs one on a single layer's bytes with the layer's start state carried in."""

    def __init__(self, data, path, initial_abs_e: bool = True, dtype=np.float32, flavour: Flavour = INDEX_FLAVOUR) -> None:
        self.data = data
        self.flavour = flavour
        self.path = path
        self.arr = scan.as_array(data)
        self.acc = _Acc()
        self.carry = _Carry()
        self.initial_abs_e = initial_abs_e
        self.fdt = dtype
        self.initial_modes = Modes(abs_e=initial_abs_e)
        self.carry.modes = self.initial_modes

    # ---- checks
    def _refuse_non_gcode(self) -> None:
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
        return finish(self)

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
        blanks, isnl, lt = scan.blank_table(seg)
        starts = lt.starts + lo
        ends = lt.ends + lo
        lines = scan.Lines(starts, ends)
        kinds = scan.classify(arr, starts, ends)
        row_li, g, cols, named = scan.parse_words(arr, lines, 0, len(starts), kinds, line_no0=line_base + 1,
                                                  placeholders=self.acc.placeholders, blanks=(blanks, isnl))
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
        fl = self.flavour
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
            if ("{" in text or "[" in text or "<" in text) and c0 in "GMT":
                m = _PLACEHOLDER.search(text)
                if m:
                    acc.placeholders.append((ln + 1, m.group(1).upper(), text))
                    parts = [p for p in parts if p[1:2] not in ("{", "[", "<")]
            if cmd in fl.sets:          # G90/G91/M82/M83: the flavour's table (gcode.machine)
                xyz, m83 = fl.after(cmd, modes.abs_xyz, not modes.abs_e)
                modes = Modes(xyz, not m83, modes.e_declared or fl.declares_e(cmd), modes.fw, modes.fan)
                mode_ev.append((ln, modes))
            elif c0 == "G":
                if cmd in ("G10", "G11") and not any(p[:1].upper() in FW_RETRACT_NOT_WITH for p in parts[1:]):
                    acc.uses_fw = True
                    modes = Modes(modes.abs_xyz, modes.abs_e, modes.e_declared, cmd == "G10", modes.fan)
                    mode_ev.append((ln, modes))
                elif cmd in ("G4", "G04"):
                    w = _words(parts, ln)
                    acc.dwell.append((ln, w.get("P", 0.0) / 1000.0 + w.get("S", 0.0)))
            elif c0 == "M":
                if cmd == "M106":
                    w = _words(parts, ln)
                    if "P" in w and w["P"] != 0:
                        continue  # another fan
                    modes = Modes(modes.abs_xyz, modes.abs_e, modes.e_declared, modes.fw, w.get("S", 255.0))
                    mode_ev.append((ln, modes))
                elif cmd == "M107":
                    if any(p.upper().startswith("P") and p[1:] not in ("", "0") for p in parts[1:]):
                        continue
                    modes = Modes(modes.abs_xyz, modes.abs_e, modes.e_declared, modes.fw, 0.0)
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

    def _m486(self, text, ln) -> None:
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

    def _exclude(self, cmd, text, ln) -> None:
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
    def _rows(self, row_line, g, cols, named, mode_ev, lim_ev) -> None:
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
        if self.flavour.e_relative_in_g91:   # Klipper: E relative while G91 holds, whatever M82 said
            abs_e = abs_e & abs_xyz
        is_set = (g == 92) | (g == 28)
        set_pos = np.flatnonzero(is_set)           # G92/G28 rows: few
        motion = ~is_set
        coords = []
        inits = (carry.x, carry.y, carry.z, carry.e)
        if len(set_pos):
            gs = g[set_pos]
            nm = named[:, set_pos]
            # G92 without words: every axis to 0 on Klipper, nothing on Marlin 2 / Prusa-Firmware
            bare92 = (gs == 92) & ~nm[[scan.CX, scan.CY, scan.CZ, scan.CE]].any(axis=0) & self.flavour.g92_bare_zeroes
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
                if not (sv == sv).any() and not (vals[set_pos] == vals[set_pos]).any():
                    sv = None       # no set row names this axis: they move nothing on it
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
        chord = dist
        isarc = motion & ((g == 2) | (g == 3))
        if np.any(isarc):
            chord = dist.copy()
            ai = np.flatnonzero(isarc)
            x0, y0, x1, y1 = pX[ai], pY[ai], X[ai], Y[ai]
            cw = g[ai] == 2
            cx, cy = arcmod.centres(x0, y0, x1, y1, cols[scan.CI, ai], cols[scan.CJ, ai], cols[scan.CR, ai], cw)
            a0, sw, rad = arcmod.sweeps(x0, y0, x1, y1, cx, cy, cw, cols[scan.CP, ai])
            dist[ai] = arcmod.lengths(sw, rad, dz[ai])
            bx = arcmod.extremes(cx, cy, rad, a0, sw)
            base = acc.n_rows
            acc.arcs.append(np.column_stack([ai + base, cx, cy, rad, a0, sw, *bx]))
        ext = motion & (de > 1e-12) & (_moves_xy(dx, dy) | isarc)
        ret = motion & (np.abs(de) > 1e-12) & ~ext
        # a move from an unknown position (before the first X/Y) is a travel of unknown length;
        # once the carried position is known, no row's is unknown
        if np.isnan(inits[0]) or np.isnan(inits[1]) or np.isnan(inits[2]):
            found = (np.isnan(pX) & ~np.isnan(X)) | (np.isnan(pY) & ~np.isnan(Y)) | (np.isnan(pZ) & ~np.isnan(Z))
            trav = motion & ~ext & ~ret & ((dist > 1e-9) | found)
        else:
            trav = motion & ~ext & ~ret & (dist > 1e-9)
        # the kinds exclude each other: the flags are sums of shifted masks (masked writes are slow)
        u8 = np.uint8
        flags = trav.view(u8) * u8(KN_TRAVEL)
        flags |= ext.view(u8) * u8(KN_EXTRUDE)
        flags |= ret.view(u8) * u8(KN_RETRACT)
        flags |= isarc.view(u8) * u8(F_ARC)
        flags |= abs_e.view(u8) * u8(F_ABS_E)
        flags |= abs_xyz.view(u8) * u8(F_ABS_XYZ)
        flags |= is_set.view(u8) * u8(F_SET)
        flags |= (named[scan.CE] & motion).view(u8) * u8(F_HAS_E)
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
        t = move_times(dx, dy, dz, dist, de, F, accel, vmax, scv, chord=chord)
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


def _moves_xy(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """hypot(dx, dy) > 1e-9, with hypot (slow) only where both steps are tiny but not zero."""
    out = (np.abs(dx) > 1e-9) | (np.abs(dy) > 1e-9)
    tiny = np.flatnonzero(~out & ((dx != 0) | (dy != 0)))
    if len(tiny):
        out[tiny] = np.hypot(dx[tiny], dy[tiny]) > 1e-9
    return out


def _ffill(v: np.ndarray, init: float) -> np.ndarray:
    """Forward fill of NaN gaps; `init` before the first value (no masked ops: they are slow)."""
    ok = v == v
    if ok.all():
        return v.copy()
    idx = np.arange(len(v))
    idx *= ok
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
