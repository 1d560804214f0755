"""A small, independent G-code interpreter for checking generated G-code, and its own tests.

It shares no code with clp_klipper.gcode (so a bug in the rewrites cannot hide
behind the same bug here). Semantics follow Marlin: G90/G91 set every axis
including E, M82/M83 then set E alone; G92 sets coordinates; G2/G3 with I/J or
R; G10/G11 firmware retraction; F is modal.
"""
from __future__ import annotations

import cmath
import math
import re
from dataclasses import dataclass, field

_TOKEN = re.compile(r"([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+))?")
_CLASSIC = re.compile(r"[GMT]\d+(\.\d+)?")
_CLASSIC_GLUED = re.compile(r"[GM]\d+[A-Z]")
_HEAD_NUM = re.compile(r"[A-Za-z]\s*(\d+(?:\.\d+)?)")


@dataclass
class Move:
    cmd: str
    start: tuple
    end: tuple
    e: float
    f: float
    kind: str            # "extrude" | "retract" (E < 0, or E-only) | "travel"
    pts: list = field(default_factory=list)  # XY points along the move (arcs sampled)
    line: str = ""

    @property
    def length(self) -> float:
        xy = sum(math.dist(a, b) for a, b in zip(self.pts, self.pts[1:]))
        return math.hypot(xy, self.end[2] - self.start[2])


@dataclass
class Interp:
    x: float | None = None
    y: float | None = None
    z: float | None = None
    e: float = 0.0
    f: float | None = None
    abs_xyz: bool = True
    abs_e: bool = True
    fw: bool = False
    moves: list = field(default_factory=list)
    commands: list = field(default_factory=list)   # every command word seen, in order
    fw_events: list = field(default_factory=list)

    def state(self) -> dict:
        r = lambda v: None if v is None else round(v, 6)
        return {"x": r(self.x), "y": r(self.y), "z": r(self.z), "e": r(self.e), "f": r(self.f),
                "abs_xyz": self.abs_xyz, "abs_e": self.abs_e, "fw": self.fw}

    def copy(self) -> "Interp":
        return Interp(self.x, self.y, self.z, self.e, self.f, self.abs_xyz, self.abs_e, self.fw)

    def run(self, text) -> "Interp":
        if isinstance(text, (bytes, bytearray)):
            text = text.decode("utf-8", "replace")
        for line in text.splitlines():
            self.step(line)
        return self

    def step(self, line: str):
        code = line.split(";", 1)[0].strip()
        if not code:
            return
        head = code.split()[0].upper()
        if not _CLASSIC.fullmatch(head) and not _CLASSIC_GLUED.match(head):
            self.commands.append(head)   # extended (Klipper) command: no motion here
            return
        words = {}
        for m in _TOKEN.finditer(code):
            words.setdefault(m.group(1).upper(), m.group(2))
        letter, num = code[0].upper(), float(_HEAD_NUM.match(code).group(1))
        cmd = f"{letter}{num:g}"
        self.commands.append(cmd)
        num_of = lambda k: float(words[k]) if words.get(k) not in (None, "") else None
        if cmd in ("G0", "G1", "G2", "G3"):
            if num_of("F") is not None:
                self.f = num_of("F")
            start = (self.x, self.y, self.z)

            def ax(k, cur):
                v = num_of(k)
                if v is None:
                    return cur
                return v if self.abs_xyz else cur + v

            nx, ny, nz = ax("X", self.x), ax("Y", self.y), ax("Z", self.z)
            de = 0.0
            if num_of("E") is not None:
                de = num_of("E") - self.e if self.abs_e else num_of("E")
                self.e = num_of("E") if self.abs_e else self.e + num_of("E")
            if cmd in ("G2", "G3"):
                pts = self._arc(start, (nx, ny), cmd == "G2", num_of("I"), num_of("J"), num_of("R"))
            elif None not in start[:2]:
                pts = [start[:2], (nx, ny)]
            else:
                pts = [(nx, ny)]
            moved = len(pts) > 1 and (cmd in ("G2", "G3") or math.dist(pts[0], pts[-1]) > 1e-9)
            kind = "extrude" if de > 1e-9 and moved else ("retract" if abs(de) > 1e-9 else "travel")
            self.moves.append(Move(cmd, start, (nx, ny, nz), de, self.f, kind, pts, line))
            self.x, self.y, self.z = nx, ny, nz
        elif cmd == "G92":
            for k in "XYZ":
                if num_of(k) is not None:
                    setattr(self, k.lower(), num_of(k))
            if num_of("E") is not None:
                self.e = num_of("E")
        elif cmd == "G90":
            self.abs_xyz = self.abs_e = True
        elif cmd == "G91":
            self.abs_xyz = self.abs_e = False
        elif cmd == "M82":
            self.abs_e = True
        elif cmd == "M83":
            self.abs_e = False
        elif cmd == "G10":
            self.fw = True
            self.fw_events.append("G10")
        elif cmd == "G11":
            self.fw = False
            self.fw_events.append("G11")

    @staticmethod
    def _arc(start, end, cw, i, j, r):
        p0, p1 = complex(*start[:2]), complex(*end)
        if i is None and j is None:
            # R form: centre on the chord's perpendicular bisector.
            chord = p1 - p0
            d = abs(chord)
            h = math.sqrt(max(r * r - d * d / 4, 0.0))
            perp = chord / d * (1j if (not cw) == (r > 0) else -1j)
            c = p0 + chord / 2 + perp * h
        else:
            c = p0 + complex(i or 0.0, j or 0.0)
        a0, a1 = cmath.phase(p0 - c), cmath.phase(p1 - c)
        sweep = a1 - a0
        if cw:
            sweep = sweep % (-2 * math.pi) if abs(p1 - p0) > 1e-9 else -2 * math.pi
            if sweep == 0:
                sweep = -2 * math.pi
        else:
            sweep = sweep % (2 * math.pi) if abs(p1 - p0) > 1e-9 else 2 * math.pi
            if sweep == 0:
                sweep = 2 * math.pi
        rad = abs(p0 - c)
        n = max(8, int(abs(sweep) / math.radians(2)))
        pts = [c + rad * cmath.exp(1j * (a0 + sweep * k / n)) for k in range(n + 1)]
        pts[0], pts[-1] = p0, p1
        return [(p.real, p.imag) for p in pts]


def extruded(moves) -> float:
    return sum(m.e for m in moves if m.kind == "extrude")


def non_print_e(moves) -> float:
    return sum(m.e for m in moves if m.kind != "extrude")


# --------------------------------------------------------------------------- the interpreter's own tests

def test_relative_and_absolute_e():
    it = Interp(0, 0, 0.2, f=1200, abs_e=False).run("G1 X10 E1\nG1 E-0.8 F2400\nG1 X20 F9000\nG1 E0.8\nG1 X30 E0.5 F600")
    assert [m.kind for m in it.moves] == ["extrude", "retract", "travel", "retract", "extrude"]
    assert extruded(it.moves) == 1.5 and abs(non_print_e(it.moves)) < 1e-12
    assert it.moves[-1].f == 600 and it.moves[2].f == 9000
    it = Interp(0, 0, 0.2, f=1200).run("M82\nG92 E0\nG1 X10 E1\nG1 E0.2\nG1 X20\nG1 E1\nG1 X30 E2")
    assert extruded(it.moves) == 2.0 and abs(non_print_e(it.moves)) < 1e-12 and it.e == 2


def test_g90_sets_e_mode_like_marlin():
    it = Interp(0, 0, 0, f=100, abs_e=False).run("G90\nG1 X1 E5")
    assert it.abs_e and it.e == 5
    it = Interp(0, 0, 0, f=100).run("G91\nG1 X1 Y1 Z1 E1\nG1 X1 E1\nM82\nG1 E3")
    assert (it.x, it.y, it.z) == (2, 1, 1) and not it.abs_xyz and it.abs_e and it.e == 3


def test_arc_length_ij_and_r():
    # Quarter circle radius 10 from (10,0) to (0,10) counter-clockwise around the origin.
    it = Interp(10, 0, 0, f=100).run("G3 X0 Y10 I-10 J0 E1")
    assert abs(it.moves[0].length - math.pi * 5) < 0.01
    it = Interp(10, 0, 0, f=100).run("G3 X0 Y10 R10 E1")
    assert abs(it.moves[0].length - math.pi * 5) < 0.01
    it = Interp(10, 0, 0, f=100).run("G2 X0 Y10 I-10 J0 E1")   # clockwise: the long way round
    assert abs(it.moves[0].length - math.pi * 15) < 0.01
    it = Interp(10, 0, 0, f=100).run("G2 X10 Y0 I-10 J0")      # full circle
    assert abs(it.moves[0].length - math.pi * 20) < 0.01 and it.moves[0].kind == "travel"


def test_extended_commands_do_not_move():
    it = Interp(0, 0, 0, f=100).run("EXCLUDE_OBJECT_START NAME=a\nG1 X5 E1\nEXCLUDE_OBJECT_END NAME=a\nG10\nG11")
    assert it.commands[0] == "EXCLUDE_OBJECT_START" and it.x == 5 and it.fw_events == ["G10", "G11"]
