"""Whole-layer and local ironing: the paper's correction pass.

`iron_pass` re-runs one layer's toolpath at the same Z with every printing
move's extrusion scaled to `flow` and its feedrate to `speed`, and returns
the G-code with a summary. The rules (see docs/rewrites.md):

* printing move (E > 0 with XY motion, lines and arcs): E x flow, explicit
  F = speed x its effective (modal) feedrate; arcs stay arcs.
* travel (no E): unchanged, explicit F = its effective feedrate.
* retraction (E < 0, with or without XY) and E-only moves: unchanged lengths.
* the filament is assumed primed at every printing move (what slicers do):
  the pass starts from the state the layer left it in and ends there again,
  so the pass's non-printing E sums to zero for a balanced file.
* the pass is written in G90 + M83 and absolute XYZ; at the end it restores
  G90/G91, M82/M83, the E coordinate (G92) and the feedrate the main print
  holds after the layer, at the position the layer ended.
* a jump in position (the start, an excluded object) is a safe hop: retract,
  lift, travel, lower, unretract. Local pieces are planned by gcode/localplan.py
  (patches merged, a short tour); between them a hop only where the travel
  crosses a wall, else a travel at layer Z (retracted when long). A local pass
  starting higher than its hop (the capture pose, `start_z`) travels at that
  height; with `leave="lifted"` it ends lifted over its last piece, modes and
  filament restored, and its caller moves on from there.
* Z never goes below the layer's Z; XY never leaves the bed (an error, not a
  move); commands that are not motion or modes (fan, temperatures,
  accelerations, messages, macros) are left out and listed in the summary.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Iterable, Sequence

from ..errors import ClpError, GcodeError
from . import localplan
from .lineparse import fmt, parse_line
from .machine import FW_RETRACT_NOT_WITH, INDEX_FLAVOUR, MOTION, Machine
from .localplan import Piece
from .model import Layer, MachineState, PrintFile

EPS = 1e-6
POS_EPS = 1e-3  # mm: closer than this counts as the same position

@dataclass(slots=True)
class Op:
    """One thing the layer does, in absolute coordinates."""

    kind: str                      # "print" | "travel" | "retract" | "fw_retract" | "fw_unretract" | "feature"
    start: tuple[float, float, float] | None
    end: tuple[float, float, float] | None
    e: float = 0.0                 # filament mm (delta)
    f: float | None = None         # effective feedrate (mm/min)
    arc: tuple | None = None       # ("G2"|"G3", i, j, r) — i, j relative to start; r for R-form
    obj: str | None = None         # object label (normalised) the op belongs to
    line: int = 0                  # 1-based line number in the file
    text: str = ""                 # feature comment text
    xy_text: tuple[str | None, str | None] = (None, None)  # original X/Y text when absolute (kept exactly)


@dataclass
class IronResult:
    gcode: str
    layer: int
    flow: float
    speed: float
    extrusion_mm: float            # filament the pass extrudes (printing moves)
    source_extrusion_mm: float     # filament of the layer's kept printing moves (x flow = extrusion_mm)
    time_s: float                  # pass time at its feedrates (length / F, no acceleration)
    source_time_s: float           # the kept moves' time at their own feedrates (same model)
    moves: int                     # printing moves emitted
    hops: int                      # safe hops (retract, lift, travel, lower, unretract)
    skipped_objects: list[str] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)   # commands left out (fan, temperatures, ...)
    local: bool = False
    # local mode: the plan (gcode/localplan.py)
    patches: list[list[int]] = field(default_factory=list)   # defect point indices per patch, in tour order
    tour_mm: float = 0.0           # travel between pieces (from the start hint to the layer's end) in the planned order
    input_tour_mm: float = 0.0     # ... in the layer's own order (what the plan saved)
    travels: int = 0               # travels at layer Z (no lift: they cross no wall)
    clearance_mm: list[float] = field(default_factory=list)  # per point: distance to the nearest ironed line
    whole_time_s: float = 0.0      # the whole-layer pass's printing time at the same speed (for the choice)

    @property
    def empty(self) -> bool:
        return self.moves == 0

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("layer", "flow", "speed", "extrusion_mm", "source_extrusion_mm", "time_s",
                                              "source_time_s", "moves", "hops", "skipped_objects", "dropped", "local",
                                              "patches", "tour_mm", "input_tour_mm", "travels", "clearance_mm", "whole_time_s")}


# --------------------------------------------------------------------------- objects

def norm_object(name: str | None) -> str | None:
    """Object names compare like Klipper/Moonraker show them: case-blind, non-alphanumerics as '_'."""
    if name is None:
        return None
    name = name.strip().strip("\"'")
    return re.sub(r"[^0-9A-Za-z]", "_", name).upper()


def _buf(data):
    """Something with find/rfind over the file's bytes (bytes, mmap, or the object under a full memoryview)."""
    if hasattr(data, "rfind"):
        return data
    if isinstance(data, memoryview) and hasattr(data.obj, "rfind") and len(data) == len(data.obj):
        return data.obj
    return bytes(data)


def _find(data, needle: bytes, start: int = 0, end: int | None = None) -> int:
    buf = _buf(data)
    return buf.find(needle, start, len(buf) if end is None else end)


def rfind_bytes(data, needle: bytes, end: int) -> int:
    return _buf(data).rfind(needle, 0, end)


def label_scheme(data) -> str | None:
    """How the file labels objects: "klipper" | "m486" | "prusa" | "cura" | None."""
    if _find(data, b"EXCLUDE_OBJECT_START") >= 0:
        return "klipper"
    if bytes(data[:6]) == b"M486 S" or _find(data, b"\nM486 S") >= 0:
        return "m486"
    if _find(data, b"\n; printing object ") >= 0:
        return "prusa"
    if _find(data, b"\n;MESH:") >= 0:
        return "cura"
    return None


def line_at(data, pos: int) -> str:
    end = _find(data, b"\n", pos)
    if end < 0:
        end = len(data)
    return bytes(data[pos:end]).decode("utf-8", "replace")


def object_label(line: str, scheme: str | None) -> tuple[bool, str | None]:
    """(is_label_line, object or None for 'no object') for one line under the file's scheme."""
    s = line.strip()
    if scheme == "klipper":
        if s.upper().startswith("EXCLUDE_OBJECT_START"):
            g = parse_line(s)
            return True, norm_object(g.param("NAME"))
        if s.upper().startswith("EXCLUDE_OBJECT_END"):
            return True, None
    elif scheme == "prusa":
        if s.startswith("; printing object "):
            return True, norm_object(s[len("; printing object "):])
        if s.startswith("; stop printing object"):
            return True, None
    elif scheme == "m486":
        if s.upper().startswith("M486"):
            g = parse_line(s)
            sv = g.get("S")
            if sv is None:
                return False, None
            return True, None if sv < 0 else norm_object(str(int(sv)))
    elif scheme == "cura":
        if s.startswith(";MESH:"):
            name = s[len(";MESH:"):]
            return True, None if name.strip() == "NONMESH" else norm_object(name)
    return False, None


def object_at(data, pos: int, scheme: str | None) -> str | None:
    """The object active just before byte `pos` (labels can span a layer start)."""
    needles = {"klipper": (b"\nEXCLUDE_OBJECT_START", b"\nEXCLUDE_OBJECT_END"),
               "prusa": (b"\n; printing object ", b"\n; stop printing object"),
               "m486": (b"\nM486 S",),
               "cura": (b"\n;MESH:",)}.get(scheme or "", ())
    best = -1
    for n in needles:
        best = max(best, rfind_bytes(data, n, pos))
    if best < 0:
        return None
    return object_label(line_at(data, best + 1), scheme)[1]


def m486_names(data) -> dict[str, str]:
    """M486 object id -> name (from `M486 S<id> A"name"` or an `M486 A` right after `M486 S`)."""
    names: dict[str, str] = {}
    last = None
    for m in re.finditer(rb"(?m)^M486[^\n]*", bytes(data)):
        g = parse_line(m.group(0))
        if g.has("S") and g.get("S") is not None:
            last = str(int(g.get("S")))
        if g.has("A") and last is not None and int(last) >= 0:
            names[last] = g.param("A") or last
    return names


# --------------------------------------------------------------------------- parsing a layer

def _arc_geometry(x0: float, y0: float, x1: float, y1: float, cw: bool, i: float | None, j: float | None,
                  r: float | None) -> tuple[float, float, float, float, float]:
    """(cx, cy, radius, start_angle, sweep) — sweep negative for clockwise."""
    if i is None and j is None and r is not None:
        dx, dy = x1 - x0, y1 - y0
        d = math.hypot(dx, dy)
        rr = abs(r)
        if d < EPS:
            raise ValueError("R-form arc with coincident end points")
        h = math.sqrt(max(rr * rr - d * d / 4.0, 0.0))
        mx, my = (x0 + x1) / 2.0, (y0 + y1) / 2.0
        # The centre is left of the chord for a short counter-clockwise arc; R < 0 picks the long arc.
        sgn = (-1.0 if cw else 1.0) * (1.0 if r > 0 else -1.0)
        cx, cy = mx - sgn * h * dy / d, my + sgn * h * dx / d
        rad = rr
    else:
        cx, cy = x0 + (i or 0.0), y0 + (j or 0.0)
        rad = math.hypot(x0 - cx, y0 - cy)
    a0 = math.atan2(y0 - cy, x0 - cx)
    a1 = math.atan2(y1 - cy, x1 - cx)
    sweep = a1 - a0
    if cw:
        while sweep >= -EPS:
            sweep -= 2 * math.pi
        if abs(x1 - x0) + abs(y1 - y0) > EPS and sweep < -2 * math.pi + EPS:
            sweep += 2 * math.pi
    else:
        while sweep <= EPS:
            sweep += 2 * math.pi
        if abs(x1 - x0) + abs(y1 - y0) > EPS and sweep > 2 * math.pi - EPS:
            sweep -= 2 * math.pi
    return cx, cy, rad, a0, sweep


def arc_points(op: Op, step_deg: float = 5.0) -> list[tuple[float, float]]:
    """Points along an arc op (ends included), for extents and distance tests."""
    x0, y0, _ = op.start
    x1, y1, _ = op.end
    cw = op.arc[0] == "G2"
    cx, cy, rad, a0, sweep = _arc_geometry(x0, y0, x1, y1, cw, op.arc[1], op.arc[2], op.arc[3])
    n = max(2, int(abs(math.degrees(sweep)) / step_deg) + 2)
    pts = [(cx + rad * math.cos(a0 + sweep * k / (n - 1)), cy + rad * math.sin(a0 + sweep * k / (n - 1))) for k in range(n)]
    pts[0], pts[-1] = (x0, y0), (x1, y1)
    return pts


def op_length(op: Op) -> float:
    if op.start is None or op.end is None:
        return 0.0
    if op.arc is not None:
        x0, y0, z0 = op.start
        x1, y1, z1 = op.end
        _, _, rad, _, sweep = _arc_geometry(x0, y0, x1, y1, op.arc[0] == "G2", op.arc[1], op.arc[2], op.arc[3])
        return math.hypot(rad * abs(sweep), z1 - z0)
    return math.dist(op.start, op.end)


def _xy_moves(a, b) -> bool:
    return a is not None and b is not None and (abs(a[0] - b[0]) > EPS or abs(a[1] - b[1]) > EPS)


def layer_ops(pf: PrintFile, layer: Layer) -> tuple[list[Op], list[str]]:
    """The layer's lines as ops in absolute coordinates, and the commands that are left out.

    The modal state is `machine.Machine` in the index's flavour, started from the layer's
    `start_state`; this function adds what ironing refuses and what it keeps."""
    m = Machine.from_state(layer.start_state, INDEX_FLAVOUR)
    scheme = label_scheme(pf.data)
    obj = object_at(pf.data, layer.byte_start, scheme)
    ops: list[Op] = []
    dropped: dict[str, None] = {}
    text = pf.layer_text(layer.index).decode("utf-8", "replace")
    for k, raw in enumerate(text.splitlines()):
        ln = layer.line_start + k
        is_label, new_obj = object_label(raw, scheme)
        if is_label:
            obj = new_obj
            continue
        g = parse_line(raw)
        cmd = g.command
        if cmd is None:
            c = (g.comment or "").strip()
            if c.startswith("TYPE:") or c.startswith("FEATURE:"):
                ops.append(Op("feature", None, None, line=ln, text=c, obj=obj))
            continue
        if cmd in MOTION:
            op = _move_op(m, g, ln, obj, pf.path)
            if op is not None:
                ops.append(op)
            continue
        if cmd == "G92" and (g.has("X") or g.has("Y") or g.has("Z")):
            raise GcodeError("G92 X/Y/Z (a coordinate shift) inside the layer: ironing cannot follow it",
                             line=ln, path=pf.path)
        if cmd == "G20":
            raise GcodeError("G20 (inches) inside the layer is not supported", line=ln, path=pf.path)
        if cmd in ("G28", "G29", "G30", "G32", "G34", "M600", "M601", "PAUSE"):
            raise GcodeError(f"{cmd} inside the layer: this layer cannot be ironed", line=ln, path=pf.path)
        step = m.apply(g)
        if cmd in ("G10", "G11") and not any(g.has(k) for k in FW_RETRACT_NOT_WITH):
            ops.append(Op("fw_retract" if cmd == "G10" else "fw_unretract", step.start, step.start, obj=obj, line=ln))
        elif cmd not in m.flavour.sets and cmd != "G92":
            dropped[cmd] = None
    return ops, list(dropped)


def _move_op(m: Machine, g, ln: int, obj: str | None, path: str | None) -> Op | None:
    """One G0-G3 line as an op (None for a move that goes nowhere and says nothing)."""
    for key in "XYZ":
        if g.get(key) is not None and not m.abs_xyz and getattr(m, key.lower()) is None:
            raise GcodeError(f"relative {key} move before the position is known", line=ln, path=path)
    abs_xyz = m.abs_xyz
    step = m.apply(g)
    start = step.start if None not in step.start else None
    end = step.end if None not in step.end else None
    arc = step.arc
    if arc is not None and arc[1] is None and arc[2] is None and arc[3] is None:
        raise GcodeError(f"{step.command} without I/J or R", line=ln, path=path)
    de = step.de
    xy_text = (g.text_of("X") if abs_xyz else None, g.text_of("Y") if abs_xyz else None)
    moved_xy = arc is not None or _xy_moves(start, end)
    if de > EPS and moved_xy and start is None:
        kind = "travel"           # extruding from an unknown position: cannot be re-run, only reached
    elif de > EPS and moved_xy:
        kind = "print"
    elif abs(de) > EPS:
        kind = "retract"          # negative E (with or without XY) or E-only: keeps its length
    else:
        kind = "travel"
    if (start is None and end is None) or (kind == "travel" and start == end
                                           and not (g.has("X") or g.has("Y") or g.has("Z"))):
        return None
    if m.f is None:
        raise GcodeError("a move with no feedrate set before it", line=ln, path=path)
    return Op(kind, start, end, de, m.f, arc, obj, ln, xy_text=xy_text)


# --------------------------------------------------------------------------- emitting

def _bed_tuple(bed) -> tuple[float, float, float, float, float | None] | None:
    if bed is None:
        return None
    if hasattr(bed, "as_bbox"):
        return (bed.xmin, bed.ymin, bed.xmax, bed.ymax, getattr(bed, "zmax", None))
    b = tuple(float(v) for v in bed)
    if len(b) == 4:
        return (*b, None)
    if len(b) == 5:
        return b  # type: ignore[return-value]
    raise ClpError(f"bed limits must be xmin,ymin,xmax,ymax[,zmax], got {bed!r}")


class _Emitter:
    """Writes the pass and keeps its own position / filament bookkeeping."""

    def __init__(self, layer: Layer, bed, lift: float, retract: float, retract_f: float, travel_f: float,
                 z_f: float, fw_retract: bool, path: str | None) -> None:
        self.layer = layer
        self.zmin = layer.z
        self.bed = bed
        self.lift = lift
        self.retract = retract
        self.retract_f = retract_f
        self.travel_f = travel_f
        self.z_f = z_f
        self.fw = fw_retract
        self.path = path
        self.lines: list[str] = []
        self.pos: tuple[float, float, float] | None = None
        self.r = 0.0           # filament relative to primed (negative = retracted)
        self.fw_out = False    # firmware-retracted right now
        self.print_e = 0.0
        self.src_e = 0.0       # the layer's own extrusion of what was kept
        self.src_t = 0.0       # ... and its time at the layer's feedrates
        self.flow = 1.0
        self.time_s = 0.0
        self.moves = 0
        self.hops = 0
        self.travels = 0
        self.keep_height = False   # local passes: see hop()
        self.start_z: float | None = None   # local passes: the height the pass starts at, when known

    # -- checks ---------------------------------------------------------------
    def _check_xy(self, x: float, y: float, line: int | None) -> None:
        if self.bed is None:
            return
        xmin, ymin, xmax, ymax, _ = self.bed
        if not (xmin - EPS <= x <= xmax + EPS and ymin - EPS <= y <= ymax + EPS):
            raise GcodeError(f"ironing layer {self.layer.index} would move to X{fmt(x)} Y{fmt(y)}, outside the bed "
                             f"X{fmt(xmin)}..{fmt(xmax)} Y{fmt(ymin)}..{fmt(ymax)}; check the bed limits",
                             line=line, path=self.path)

    def _z(self, z: float) -> float:
        z = max(z, self.zmin)  # never below the layer
        if self.bed is not None and self.bed[4] is not None and z > self.bed[4] + EPS:
            raise GcodeError(f"ironing layer {self.layer.index} would lift to Z{fmt(z)}, above the bed's Z limit "
                             f"{fmt(self.bed[4])}", path=self.path)
        return z

    # -- primitives -----------------------------------------------------------
    def raw(self, line: str) -> None:
        self.lines.append(line)

    def e_only(self, de: float, comment: str) -> None:
        if abs(de) <= EPS:
            return
        self.lines.append(f"G1 E{fmt(de, 5)} F{fmt(self.retract_f, 1)} ; {comment}")
        self.r += de
        self.time_s += abs(de) / self.retract_f * 60.0

    def go(self, x: float, y: float, z: float, f: float, comment: str = "", xy_text=(None, None), line=None) -> None:
        z = self._z(z)
        self._check_xy(x, y, line)
        words = []
        if self.pos is None or abs(self.pos[0] - x) > EPS or xy_text[0] is not None:
            words.append("X" + (xy_text[0] or fmt(x)))
        if self.pos is None or abs(self.pos[1] - y) > EPS or xy_text[1] is not None:
            words.append("Y" + (xy_text[1] or fmt(y)))
        if self.pos is None or abs(self.pos[2] - z) > EPS:
            words.append("Z" + fmt(z))
        if not words:
            return
        if self.pos is not None:
            self.time_s += math.dist(self.pos, (x, y, z)) / f * 60.0
        self.lines.append("G1 " + " ".join(words) + f" F{fmt(f, 1)}" + (f" ; {comment}" if comment else ""))
        self.pos = (x, y, z)

    def lift_z(self, z: float) -> None:
        z = self._z(z)
        if abs(self.pos[2] - z) > EPS:
            self.time_s += abs(self.pos[2] - z) / self.z_f * 60.0
            self.lines.append(f"G1 Z{fmt(z)} F{fmt(self.z_f, 1)} ; lift")
            self.pos = (self.pos[0], self.pos[1], z)

    # -- compound moves ---------------------------------------------------------
    def retract_for_travel(self) -> None:
        if self.fw:
            if not self.fw_out:
                self.lines.append("G10 ; retract (firmware)")
                self.fw_out = True
            return
        if self.retract > 0 and self.r > -self.retract + EPS:
            self.e_only(-self.retract - self.r, "retract")

    def hop(self, target: tuple[float, float, float], line=None) -> None:
        """Retract, lift, travel, lower — the way from anywhere to `target` that cannot touch the part.
        A local pass (`keep_height`) travels at the height it is at when that is already `lift`
        above the layer and the target (the start from the capture pose) instead of climbing further."""
        self.hops += 1
        self.retract_for_travel()
        tz = self._z(target[2])
        here = self.pos[2] if self.pos else self.start_z if self.start_z is not None else self.zmin
        if self.keep_height:
            safe = max(max(tz, self.zmin) + self.lift, here)
        else:
            safe = max(tz, self.zmin, self.pos[2] if self.pos else self.zmin) + self.lift
        safe = self._z(safe)
        if self.pos is None:
            self.lines.append(f"G1 Z{fmt(safe)} F{fmt(self.z_f, 1)} ; lift")
            self._check_xy(target[0], target[1], line)
            self.lines.append(f"G1 X{fmt(target[0])} Y{fmt(target[1])} F{fmt(self.travel_f, 1)} ; travel")
            self.pos = (target[0], target[1], safe)
        else:
            self.lift_z(safe)
            self.go(target[0], target[1], safe, self.travel_f, "travel", line=line)
        if abs(self.pos[2] - tz) > EPS:
            self.time_s += abs(self.pos[2] - tz) / self.z_f * 60.0
            self.lines.append(f"G1 Z{fmt(tz)} F{fmt(self.z_f, 1)} ; lower")
            self.pos = (self.pos[0], self.pos[1], tz)

    def prime(self) -> None:
        """Be primed (the state slicers print in) before a printing move."""
        if self.fw_out:
            self.lines.append("G11 ; unretract (firmware)")
            self.fw_out = False
        if abs(self.r) > EPS:
            self.e_only(-self.r, "unretract")
        self.r = 0.0

    def at(self, p) -> bool:
        return self.pos is not None and p is not None and math.dist(self.pos, (p[0], p[1], max(p[2], self.zmin))) <= POS_EPS

    def print_move(self, op: Op, e: float, f: float, start=None, end=None, arc=True) -> None:
        """A printing (or replayed) move from the current position to `end`."""
        end = end or op.end
        z = self._z(end[2])
        words = []
        if op.arc is not None and arc:
            for p in arc_points(op):
                self._check_xy(p[0], p[1], op.line)
            words.append("X" + (op.xy_text[0] or fmt(end[0])))
            words.append("Y" + (op.xy_text[1] or fmt(end[1])))
            if self.pos is None or abs(self.pos[2] - z) > EPS:
                words.append("Z" + fmt(z))
            if op.arc[3] is not None and op.arc[1] is None and op.arc[2] is None:
                words.append("R" + fmt(op.arc[3], 4))
            else:
                words.append("I" + fmt(op.arc[1] or 0.0, 4))
                words.append("J" + fmt(op.arc[2] or 0.0, 4))
            cmd = op.arc[0]
            length = op_length(op)
        else:
            self._check_xy(end[0], end[1], op.line)
            full = start is None or (start == op.start and end == op.end)
            if self.pos is None or abs(self.pos[0] - end[0]) > EPS or (full and op.xy_text[0]):
                words.append("X" + ((op.xy_text[0] if full and op.xy_text[0] else None) or fmt(end[0])))
            if self.pos is None or abs(self.pos[1] - end[1]) > EPS or (full and op.xy_text[1]):
                words.append("Y" + ((op.xy_text[1] if full and op.xy_text[1] else None) or fmt(end[1])))
            if self.pos is None or abs(self.pos[2] - z) > EPS:
                words.append("Z" + fmt(z))
            cmd = "G1"
            length = math.dist(self.pos, (end[0], end[1], z)) if self.pos else 0.0
        if e != 0.0:
            # Tiny scaled extrusions keep more digits (never "E0", which would turn them into travels).
            words.append("E" + fmt(e, 5 if abs(e) >= 1e-4 else 8))
        words.append("F" + fmt(f, 1))
        self.lines.append(cmd + " " + " ".join(words))
        if length > 0:
            self.time_s += length / f * 60.0
        elif abs(e) > EPS:
            self.time_s += abs(e) / f * 60.0
        self.pos = (end[0], end[1], z)


def retraction_defaults(ops: Sequence[Op]) -> tuple[float, float]:
    """The layer's retraction length and speed (E-only negative moves); (0, 2100) when it has none."""
    lens = [(-o.e, o.f) for o in ops if o.kind == "retract" and o.e < 0 and not _xy_moves(o.start, o.end)]
    if not lens:
        return 0.0, 2100.0
    length = max(l for l, _ in lens)
    speeds = [f for l, f in lens if f]
    return length, (speeds[0] if speeds else 2100.0)


def travel_feedrate(ops: Sequence[Op]) -> float:
    fs = [o.f for o in ops if o.kind == "travel" and o.f and _xy_moves(o.start, o.end)]
    return max(fs) if fs else 6000.0


def _disc_span(x0: float, y0: float, dx: float, dy: float, px: float, py: float, m: float):
    """The parameter interval of the move x0,y0 + t (dx, dy), t in [0, 1], within `m` of (px, py)."""
    a = dx * dx + dy * dy
    fx, fy = x0 - px, y0 - py
    if a < EPS * EPS:
        return (0.0, 1.0) if fx * fx + fy * fy <= m * m else None
    b = 2 * (fx * dx + fy * dy)
    c = fx * fx + fy * fy - m * m
    disc = b * b - 4 * a * c
    if disc < 0:
        return None
    sq = math.sqrt(disc)
    t0, t1 = max(0.0, (-b - sq) / (2 * a)), min(1.0, (-b + sq) / (2 * a))
    return (t0, t1) if t1 > t0 else None


def _band_span(x0: float, y0: float, dx: float, dy: float, a_: tuple[float, float], b_: tuple[float, float], m: float):
    """The parameter interval of the move within the rectangle of the axis a_-b_ widened by `m`
    on both sides (the middle of a capsule; its round ends are discs)."""
    ux, uy = b_[0] - a_[0], b_[1] - a_[1]
    length = math.hypot(ux, uy)
    ux, uy = ux / length, uy / length
    lo, hi = 0.0, 1.0
    # along the axis: 0 <= (p - a) . u <= length; across it: |(p - a) . n| <= m
    for (cx, cy), vmin, vmax in (((ux, uy), 0.0, length), ((-uy, ux), -m, m)):
        s0 = (x0 - a_[0]) * cx + (y0 - a_[1]) * cy
        ds = dx * cx + dy * cy
        if abs(ds) < 1e-12:
            if not (vmin <= s0 <= vmax):
                return None
            continue
        t_a, t_b = (vmin - s0) / ds, (vmax - s0) / ds
        lo, hi = max(lo, min(t_a, t_b)), min(hi, max(t_a, t_b))
        if hi <= lo:
            return None
    return (lo, hi)


def _clip_to_points(op: Op, points: Sequence[tuple[float, float]], margin, axes=None) -> list[tuple[float, float]]:
    """Parameter intervals [t0, t1] of a straight move that lie within `margin` (one radius, or one per
    point) of any point (of its axis, for a point with one: a capsule)."""
    radii = [margin] * len(points) if isinstance(margin, (int, float)) else list(margin)
    (x0, y0, _), (x1, y1, _) = op.start, op.end
    dx, dy = x1 - x0, y1 - y0
    spans = []
    for k, ((px, py), m) in enumerate(zip(points, radii)):
        a_, b_ = localplan.axis_ends((px, py), axes[k] if axes else None)
        found = [_disc_span(x0, y0, dx, dy, a_[0], a_[1], m)]
        if a_ != b_:
            found += [_disc_span(x0, y0, dx, dy, b_[0], b_[1], m), _band_span(x0, y0, dx, dy, a_, b_, m)]
        spans += [sp for sp in found if sp is not None]
    spans.sort()
    merged: list[list[float]] = []
    for t0, t1 in spans:
        if merged and t0 <= merged[-1][1] + EPS:
            merged[-1][1] = max(merged[-1][1], t1)
        else:
            merged.append([t0, t1])
    return [(a_, b_) for a_, b_ in merged]


def _lerp(p, q, t) -> tuple[float, float, float]:
    return (p[0] + (q[0] - p[0]) * t, p[1] + (q[1] - p[1]) * t, p[2] + (q[2] - p[2]) * t)


def iron_pass(pf: PrintFile, layer_index: int, flow: float = 0.2, speed: float = 0.6, excluded: Iterable[str] = (),
              bed=None, points: Sequence[tuple[float, float]] | None = None, margin: float = 3.0,
              lift: float = 1.0, retract: float | None = None, merge_mm: float = 1.0,
              start_xy: tuple[float, float] | None = None, radii: Sequence[float] | None = None,
              axes: Sequence[tuple[float, float] | None] | None = None, start_z: float | None = None,
              leave: str = "layer", end_xy: tuple[float, float] | None = None,
              leave_z: float | None = None) -> IronResult:
    """The ironing pass for one layer and its summary (see the module doc)."""
    if not (0.0 < flow <= 1.0) or math.isnan(flow):
        raise ClpError(f"flow must be in (0, 1], got {flow}")
    if not (0.0 < speed <= 1.0) or math.isnan(speed):
        raise ClpError(f"speed must be in (0, 1], got {speed}")
    if points is not None and not (margin > 0):
        raise ClpError(f"margin must be > 0 mm, got {margin}")
    if points is not None and radii is not None and (len(radii) != len(points) or not all(r > 0 for r in radii)):
        raise ClpError("radii: one radius > 0 mm per point")
    if points is not None and axes is not None and len(axes) != len(points):
        raise ClpError("axes: one half-axis (dx, dy) or None per point")
    if merge_mm < 0:
        raise ClpError(f"merge_mm must be >= 0 mm, got {merge_mm}")
    reach = list(radii) if points is not None and radii is not None else None if points is None else [margin] * len(points)
    if lift < 0:
        raise ClpError(f"lift must be >= 0 mm, got {lift}")
    if leave not in ("layer", "lifted"):
        raise ClpError(f"leave must be layer or lifted, got {leave!r}")
    layer = pf.layer(layer_index)
    pf.refuse_placeholders([layer], "the ironing pass")
    bed_t = _bed_tuple(bed if bed is not None else pf.bed)
    ops, dropped = layer_ops(pf, layer)
    excl = {norm_object(n) for n in excluded if n}
    if excl and label_scheme(pf.data) == "m486":
        # M486 objects are numbered; let users name them as the file does.
        for oid, name in m486_names(pf.data).items():
            if norm_object(name) in excl:
                excl.add(norm_object(oid))
    r_len, r_f = retraction_defaults(ops)
    if retract is not None:
        if retract < 0:
            raise ClpError(f"retract must be >= 0 mm, got {retract}")
        r_len = retract
    fw = any(o.kind.startswith("fw_") for o in ops) or (pf.uses_fw_retract and r_len == 0)
    z_fs = [o.f for o in ops if o.kind == "travel" and o.f and not _xy_moves(o.start, o.end)]
    z_f = min(z_fs) if z_fs else 600.0
    em = _Emitter(layer, bed_t, lift, r_len, r_f, travel_feedrate(ops), z_f, fw, pf.path)
    em.flow = flow
    if points is not None:
        em.keep_height = True
        em.start_z = start_z
    if pf.vase_mode:
        # A spiral layer climbs to its Z: follow it; the floor is the lowest Z the layer printed at.
        zs = [min(o.start[2], o.end[2]) for o in ops if o.kind == "print" and o.start and o.end]
        em.zmin = min([layer.z] + zs)

    # The state the layer leaves the filament in, relative to primed (what the pass starts and ends in).
    prints = [k for k, o in enumerate(ops) if o.kind == "print"]
    tail = 0.0
    tail_fw = layer.end_state.fw_retracted
    if prints:
        for o in ops[prints[-1] + 1:]:
            if o.kind == "retract":
                tail += o.e
    em.r = tail
    em.fw_out = tail_fw and fw

    local = points is not None
    if local:
        within = fmt(margin) if radii is None else f"{fmt(min(reach))}-{fmt(max(reach))}"
        mode = f"local (within {within} mm of {len(points)} point{'s' if len(points) != 1 else ''})"
    else:
        mode = "whole layer"
    em.raw(f"; clp iron layer {layer.index} Z{fmt(layer.z)} flow {fmt(flow)} speed {fmt(speed)} {mode}")
    em.raw("G90")
    em.raw("M83")
    skipped: dict[str, None] = {}
    replayed = False  # every op since the previous kept printing move was emitted as-is (same filament state)
    pieces: list[Piece] = []
    whole_t = 0.0
    for op in ops[prints[0]:prints[-1] + 1] if prints else ():
        if op.obj is not None and op.obj in excl:
            if op.kind == "print":
                skipped[op.obj] = None
            replayed = False
        elif local:
            if op.kind == "print":
                pieces += _local_pieces(op, points, reach, axes)
                whole_t += op_length(op) / (speed * op.f) * 60.0
        else:
            replayed = _replay(em, op, flow, speed, replayed)
    pl = None
    lifted = local and leave == "lifted"
    if local and pieces:
        end = layer.end_state
        layer_end = (end.x, end.y) if None not in (end.x, end.y) else None
        # the tour ends where the nozzle goes next: the layer's end, or (lifted) the caller's next place
        tour_end = end_xy if lifted else layer_end
        pl = localplan.plan(pieces, points, reach, merge_mm, start_xy, tour_end, axes)
        back = (end.x, end.y, end.z) if layer_end is not None and end.z is not None and not lifted else None
        _local_emit(em, pl, localplan.wall_edges([lp.points for lp in layer.loops]), flow, speed, back)

    if em.moves == 0:
        why = "every object on it is excluded" if skipped or (excl and prints) else (
            "no printing move lies within the margin of the points" if local else "it has no printing moves")
        return IronResult(f"; clp iron layer {layer.index}: nothing to iron ({why})\n", layer.index, flow, speed,
                          0.0, 0.0, 0.0, 0.0, 0, 0, list(skipped), dropped, local)
    _leave_as_the_layer_did(em, layer.end_state, tail, tail_fw, lifted_to=(leave_z if leave_z is not None else -math.inf)
                            if lifted else None)
    em.raw(f"; clp iron layer {layer.index} end" + (" (lifted: the caller moves on from here)" if lifted else ""))
    res = IronResult("\n".join(em.lines) + "\n", layer.index, flow, speed, em.print_e, em.src_e, em.time_s,
                     em.src_t, em.moves, em.hops, list(skipped), dropped, local)
    if pl is not None:
        res.patches, res.tour_mm, res.input_tour_mm = pl.patches, round(pl.tour_mm, 3), round(pl.input_tour_mm, 3)
        res.travels, res.whole_time_s = em.travels, round(whole_t, 3)
        res.clearance_mm = [round(c, 3) for c in _clearance(points, pieces)]
    return res


def _printed(em: _Emitter, op: Op, e: float, length: float) -> None:
    em.print_e += e
    em.moves += 1
    em.src_e += e / em.flow
    em.src_t += length / op.f * 60.0


def _replay(em: _Emitter, op: Op, flow: float, speed: float, replayed: bool) -> bool:
    """Whole-layer mode: one op of the layer, re-run; returns the new `replayed` flag."""
    if op.kind == "feature":
        em.raw(f";{op.text}")
    elif op.kind == "print":
        if not em.at(op.start):
            em.hop(op.start, op.line)
            replayed = False
        if replayed:
            em.r = 0.0   # the same retractions as the original since its last printing move: primed as it was
        em.prime()
        em.print_move(op, flow * op.e, speed * op.f)
        _printed(em, op, flow * op.e, op_length(op))
        return True
    elif op.kind == "travel" and op.end is not None:
        if not em.at(op.start):
            em.hop(op.end, op.line)
            return False
        em.print_move(op, 0.0, op.f)
    elif op.kind == "retract":
        wipe_move = op.end is not None and _xy_moves(op.start, op.end)
        if wipe_move and not em.at(op.start):
            return False   # a wipe-retract from somewhere we are not: leave it out
        if wipe_move:
            em.print_move(op, op.e, op.f)
        else:
            em.lines.append(f"G1 E{fmt(op.e, 5)} F{fmt(op.f, 1)}")
            em.time_s += abs(op.e) / op.f * 60.0
        em.r += op.e
    elif op.kind == "fw_retract":
        if not em.fw_out:
            em.raw("G10")
        em.fw_out = True
    elif op.kind == "fw_unretract":
        if em.fw_out:
            em.raw("G11")
        em.fw_out = False
    return replayed


def _local_pieces(op: Op, points, reach: Sequence[float], axes=None) -> list[Piece]:
    """Local mode: the parts of one printing move within each point's radius (`reach`) of the points
    or their axes (an arc: whole or nothing), each tagged with its nearest point (its patch)."""
    ends = [localplan.axis_ends(p, axes[k] if axes else None) for k, p in enumerate(points)]
    if op.arc is not None:
        apts = arc_points(op)
        hit = any(localplan.dist_to_axis(c, *ab) <= m for c in apts for ab, m in zip(ends, reach))
        if not hit:
            return []
        mid = apts[len(apts) // 2]
        near = min(range(len(points)), key=lambda k: localplan.dist_to_axis(mid, *ends[k]))
        return [Piece(op, op.start, op.end, op.e, op_length(op), near, reversible=False)]
    out = []
    for t0, t1 in _clip_to_points(op, points, reach, axes):
        p0, p1 = _lerp(op.start, op.end, t0), _lerp(op.start, op.end, t1)
        length = math.dist(p0, p1)
        if length < 0.01:
            continue
        mid = ((p0[0] + p1[0]) / 2, (p0[1] + p1[1]) / 2)
        near = min(range(len(points)), key=lambda k: localplan.dist_to_axis(mid, *ends[k]))
        out.append(Piece(op, p0, p1, op.e * (t1 - t0), length, near))
    return out


def _local_emit(em: _Emitter, pl: "localplan.Plan", edges, flow: float, speed: float, end):
    """The planned pieces; between them a travel at layer Z (retracted when long) unless it crosses a
    wall (then a hop); at the end the same way back to where the layer ended."""
    for seq in pl.pieces:
        for pc in seq:
            _local_travel(em, pc.start, edges, pc.op.line)
            em.prime()
            em.print_move(pc.op, flow * pc.e, speed * pc.op.f, start=pc.start, end=pc.end)
            _printed(em, pc.op, flow * pc.e, pc.length)
    if end is not None:
        _local_travel(em, end, edges, None)


def _local_travel(em: _Emitter, target, edges, line):
    if em.at(target):
        return
    z = max(target[2], em.zmin)
    if em.pos is None or abs(em.pos[2] - z) > EPS or localplan.crosses_wall(em.pos[:2], target[:2], edges):
        em.hop(target, line)
        return
    if math.dist(em.pos[:2], target[:2]) > localplan.RETRACT_MIN_MM:
        em.retract_for_travel()
    em.travels += 1
    em.go(target[0], target[1], z, em.travel_f, "travel", line=line)


def _clearance(points, pieces: Sequence[Piece]) -> list[float]:
    """Per point: the distance to the nearest ironed line."""
    out = []
    for px, py in points:
        best = math.inf
        for pc in pieces:
            if pc.op.arc is not None:
                best = min(best, min(math.hypot(px - x, py - y) for x, y in arc_points(pc.op)))
                continue
            (x0, y0, _), (x1, y1, _) = pc.p0, pc.p1
            dx, dy = x1 - x0, y1 - y0
            den = dx * dx + dy * dy
            t = 0.0 if den < EPS * EPS else max(0.0, min(1.0, ((px - x0) * dx + (py - y0) * dy) / den))
            best = min(best, math.hypot(px - x0 - t * dx, py - y0 - t * dy))
        out.append(best)
    return out


def _leave_as_the_layer_did(em: _Emitter, end: MachineState, tail: float, tail_fw: bool,
                            lifted_to: float | None = None) -> None:
    """Back at the layer's end position, filament, modes, E coordinate and feedrate as the main print has them.
    `lifted_to` (a local pass whose caller moves on): the position is left to the caller; the filament
    as the layer left it, then straight up off the last piece, `lift` above the layer or to `lifted_to`."""
    target = (end.x, end.y, end.z) if None not in (end.x, end.y, end.z) else None
    lift_off = lifted_to is not None and em.pos is not None
    if not lift_off and target is not None and not em.at(target):
        em.hop(target)
    if em.fw:
        if tail_fw and not em.fw_out:
            em.raw("G10 ; as the layer left it")
            em.fw_out = True
        elif not tail_fw and em.fw_out:
            em.raw("G11 ; as the layer left it")
            em.fw_out = False
    em.e_only(tail - em.r, "filament as the layer left it")
    if lift_off:
        em.lift_z(max(em.pos[2], em.zmin + em.lift, lifted_to))
    em.raw("G90" if end.absolute_xyz else "G91")
    em.raw("M82" if end.absolute_e else "M83")
    em.raw(f"G92 E{fmt(end.e, 5)}")
    if end.f is not None:
        em.raw(f"G1 F{fmt(end.f, 3)}")


def iron_layer(pf: PrintFile, layer_index: int, flow: float = 0.2, speed: float = 0.6, excluded: Iterable[str] = (),
               bed=None, points: Sequence[tuple[float, float]] | None = None, margin: float = 3.0) -> str:
    """The ironing G-code for one layer (whole layer, or local around `points`)."""
    return iron_pass(pf, layer_index, flow, speed, excluded, bed, points, margin).gcode


def iron_stats(pf: PrintFile, layer_index: int, **kw) -> dict:
    """The pass's summary (extrusion, time at speed, moves, hops) without the G-code."""
    return iron_pass(pf, layer_index, **kw).as_dict()
