"""One modal G-code machine: what a firmware holds after each line, per firmware flavour.

    m = Machine(flavour=PRUSA)
    m.apply("M83")
    step = m.apply("G1 X10 Y5 E0.4 F1800")     # step.start, step.end, step.de
    m.abs_e                                    # False: E is relative

Every reader that follows G-code line by line uses this model: the ironing pass's
interpreter (`iron.layer_ops`), the simulated printer (`hosts.sim`) and the Marlin
streamer's modal state (`hosts.marlin.host.Modal`). The vectorised index
(`gcode.index`) cannot call `apply` per line; it reads the same rules as data from
`Flavour.sets` (see `INDEX_FLAVOUR`). Only the fake firmware (`hosts.marlin.fakefw`)
keeps its own model, on purpose: it is the independent test double the host is
checked against.

The flavours differ where the firmware sources differ (docs/gcode.md, "Firmware
flavours"):

* G90/G91 and E. Marlin 2 (`set_relative_mode`) sets every axis, E included, so
  `M83` then `G90` makes E absolute again. Prusa-Firmware (3.x `Marlin_main.cpp`,
  cases 90/91) changes X, Y, Z only; E follows M82/M83 alone. Klipper
  (`gcode_move.py`) keeps M82/M83 through G90/G91, but reads E relative while G91
  holds, whatever M82 said (`not absolute_coord or not absolute_extrude`).
* G92 without words: Klipper makes the current position 0 on every axis
  (`base_position = last_position`); Marlin 2 and Prusa-Firmware change nothing.
* G2/G3: the end point is X/Y/Z as G0/G1 read them, I/J are offsets from the start,
  R > 0 the short way and R < 0 the long way (Marlin's rule). Klipper
  (`gcode_arcs.py`) refuses R, refuses arcs under G91 and refuses an arc without
  I/J: `apply` raises `Refused` with Klipper's message, as Klipper ends the print there.
* G10/G11 (firmware retraction, where the firmware has it: Marlin/Prusa FWRETRACT,
  Klipper `[firmware_retraction]`): the same in all three; a second G10 while
  retracted does nothing. A G10/G11 with P, L, R or S words is not a retraction
  (G10 L2/L20 sets work offsets elsewhere; Marlin's G10 S1 swap retraction is not
  modelled).

Model assumptions shared by all flavours: G28 puts the axes it names (all when it
names none) at 0; a relative move from an unknown position leaves that axis unknown
(None); M106 without S is full speed (255) and only fan 0 (no P, or P0) is followed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from .lineparse import GLine, parse_line
from .model import MachineState

MOTION = frozenset({"G0", "G1", "G2", "G3"})
# G10/G11 with one of these words is not a firmware retraction (one rule for the index too)
FW_RETRACT_NOT_WITH = "PLRS"


class Refused(ValueError):
    """The flavour's firmware refuses the line (Klipper's message); the machine is unchanged."""


@dataclass(frozen=True)
class Flavour:
    """A firmware's rules for the modal commands, as data (the vectorised index reads them too)."""

    name: str
    # G90/G91/M82/M83 -> (XYZ absolute, M83 set) the command leaves; None: that mode is unchanged
    sets: dict[str, tuple[bool | None, bool | None]]
    e_relative_in_g91: bool     # E reads relative while G91 holds, whatever M82 said (Klipper)
    g92_bare_zeroes: bool       # G92 without words makes every axis 0 (Klipper)
    arc_r: bool                 # G2/G3 R form accepted
    arc_in_g91: bool            # G2/G3 accepted under G91
    source: str                 # where the rules were read

    def e_absolute(self, abs_xyz: bool, m83: bool) -> bool:
        """Whether a G1 E word is an absolute E coordinate in this state."""
        return not m83 and (abs_xyz or not self.e_relative_in_g91)

    def after(self, cmd: str, abs_xyz: bool, m83: bool) -> tuple[bool, bool]:
        """(abs_xyz, m83) after one of G90/G91/M82/M83 (unchanged for any other command)."""
        xyz, e = self.sets.get(cmd, (None, None))
        return (abs_xyz if xyz is None else xyz, m83 if e is None else e)

    def declares_e(self, cmd: str) -> bool:
        """The command sets the E mode (so the file's E mode is no longer the firmware default)."""
        return self.sets.get(cmd, (None, None))[1] is not None


_E_ONLY = {"M82": (None, False), "M83": (None, True)}
MARLIN2 = Flavour("marlin2", {"G90": (True, False), "G91": (False, True), **_E_ONLY},
                  e_relative_in_g91=False, g92_bare_zeroes=False, arc_r=True, arc_in_g91=True,
                  source="Marlin 2.x gcode.h set_relative_mode(), G92.cpp, G2_G3.cpp")
PRUSA = Flavour("prusa", {"G90": (True, None), "G91": (False, None), **_E_ONLY},
                e_relative_in_g91=False, g92_bare_zeroes=False, arc_r=True, arc_in_g91=True,
                source="Prusa-Firmware 3.x Marlin_main.cpp (G90/G91 'E axis is left intact', gcode_G92)")
KLIPPER = Flavour("klipper", {"G90": (True, None), "G91": (False, None), **_E_ONLY},
                  e_relative_in_g91=True, g92_bare_zeroes=True, arc_r=False, arc_in_g91=False,
                  source="Klipper klippy/extras/gcode_move.py cmd_G1/G90/G91/M82/M83/G92, gcode_arcs.py")
FLAVOURS: dict[str, Flavour] = {f.name: f for f in (MARLIN2, PRUSA, KLIPPER)}

# The index, the ironing pass and the simulator read a file as Marlin 2 does. Slicers write
# M82/M83 right after their G90 (or no G90, Cura), so the flavours agree on real files: every
# corpus file gives the same layers in all three. They differ on an M83 followed by a later
# G90 (E absolute here, relative on Prusa-Firmware and Klipper), on E under G91 and on a
# bare G92 (docs/gcode.md, "Firmware flavours").
INDEX_FLAVOUR = MARLIN2


def flavour(name: str | Flavour) -> Flavour:
    if isinstance(name, Flavour):
        return name
    try:
        return FLAVOURS[name.lower()]
    except KeyError:
        raise ValueError(f"unknown firmware flavour {name!r}: one of {', '.join(FLAVOURS)}") from None


Point = tuple[float | None, float | None, float | None]


@dataclass(slots=True)
class Step:
    """What one command line did."""

    command: str
    line: GLine
    start: Point
    end: Point
    de: float = 0.0                          # filament mm pushed (< 0: drawn back) by this line's E word
    arc: tuple[str, float | None, float | None, float | None] | None = None   # (G2|G3, I, J, R)
    centre: tuple[float, float] | None = None   # arc centre, when start and end are known
    fw: str | None = None                    # "retract" / "unretract" (G10/G11 that change the state)


@dataclass
class Machine:
    """The modal state: position (G-code coordinates), E, feedrate, modes, G92 shifts, fan."""

    x: float | None = None
    y: float | None = None
    z: float | None = None
    e: float = 0.0
    f: float | None = None
    abs_xyz: bool = True
    m83: bool = False                        # the E mode as M82/M83 (or Marlin 2's G90/G91) left it
    fan: float | None = None                 # last M106 S of fan 0 (0..255)
    retracted: bool = False                  # between G10 and G11
    e_declared: bool = False                 # the file set the E mode
    shift: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])   # sum of G92 shifts X Y Z E
    flavour: Flavour = MARLIN2

    # ---- reading
    @property
    def abs_e(self) -> bool:
        """E words are absolute coordinates now (the flavour decides from G90/G91 and M82/M83)."""
        return self.flavour.e_absolute(self.abs_xyz, self.m83)

    @property
    def pos(self) -> Point:
        return (self.x, self.y, self.z)

    @pos.setter
    def pos(self, xyz) -> None:
        self.x, self.y, self.z = xyz

    @classmethod
    def from_state(cls, st: MachineState, flavour: Flavour = INDEX_FLAVOUR) -> Machine:
        """A machine in the index's state at a layer start."""
        return cls(st.x, st.y, st.z, st.e, st.f, st.absolute_xyz, not st.absolute_e, st.fan, st.fw_retracted,
                   st.e_mode_declared, flavour=flavour)

    def state(self) -> MachineState:
        return MachineState(self.x, self.y, self.z, self.e, self.f, self.abs_xyz, self.abs_e, self.e_declared,
                            self.retracted, self.fan)

    # ---- the one interpreter
    def apply(self, line: str | GLine) -> Step | None:
        """Run one line; the step it made (None for blank and comment lines)."""
        g = parse_line(line) if isinstance(line, str) else line
        cmd = g.command
        if cmd is None:
            return None
        start = self.pos
        if cmd in MOTION:
            return self._move(g, cmd, start)
        step = Step(cmd, g, start, start)
        if cmd in self.flavour.sets:
            self.abs_xyz, self.m83 = self.flavour.after(cmd, self.abs_xyz, self.m83)
            self.e_declared = self.e_declared or self.flavour.declares_e(cmd)
        elif cmd == "G92":
            self._g92(g)
            step.end = self.pos
        elif cmd == "G28":
            named = [a for a in "XYZ" if g.has(a)]
            for a in named or "XYZ":
                setattr(self, a.lower(), 0.0)
            step.end = self.pos
        elif cmd in ("G10", "G11"):
            if not any(g.has(k) for k in FW_RETRACT_NOT_WITH) and self.retracted != (cmd == "G10"):
                self.retracted = cmd == "G10"
                step.fw = "retract" if self.retracted else "unretract"
        elif cmd == "M106":
            if not g.get("P"):
                self.fan = g.get("S", 255.0)
        elif cmd == "M107":
            if not g.get("P"):
                self.fan = 0.0
        return step

    def _move(self, g: GLine, cmd: str, start: Point) -> Step:
        arc = None
        if cmd in ("G2", "G3"):
            arc = (cmd, g.get("I"), g.get("J"), g.get("R"))
            self._check_arc(arc)
        fv = g.get("F")
        if fv is not None:
            self.f = fv
        end = tuple(self._axis(g, a, cur) for a, cur in zip("XYZ", start))
        de = 0.0
        ev = g.get("E")
        if ev is not None:
            if self.abs_e:
                de, self.e = ev - self.e, ev
            else:
                de, self.e = ev, self.e + ev
        self.x, self.y, self.z = end
        step = Step(cmd, g, start, end, de, arc)
        if arc is not None and None not in start[:2] and None not in end[:2]:
            step.centre = arc_centre(start, end, arc)
        return step

    def _axis(self, g: GLine, a: str, cur: float | None) -> float | None:
        v = g.get(a)
        if v is None:
            return cur
        if self.abs_xyz:
            return v
        return None if cur is None else cur + v

    def _check_arc(self, arc) -> None:
        fl = self.flavour
        if not fl.arc_in_g91 and not self.abs_xyz:
            raise Refused("G2/G3 does not support relative move mode")
        if not fl.arc_r and arc[3] is not None:
            raise Refused("G2/G3 does not support R moves")
        if not fl.arc_r and not (arc[1] or arc[2]):
            raise Refused("G2/G3 requires IJ, IK or JK parameters")

    def _g92(self, g: GLine) -> None:
        words = [(i, a, g.get(a)) for i, a in enumerate("XYZE")]
        given = [(i, a, v) for i, a, v in words if v is not None]
        if not given and self.flavour.g92_bare_zeroes:
            given = [(i, a, 0.0) for i, a, _ in words]
        for i, a, v in given:
            cur = self.e if a == "E" else getattr(self, a.lower())
            if cur is not None:
                self.shift[i] += cur - v
            if a == "E":
                self.e = v
            else:
                setattr(self, a.lower(), v)


def arc_centre(start: Point, end: Point, arc) -> tuple[float, float]:
    """The centre of an arc: I/J offsets from the start, else the R form (R < 0: the long way)."""
    cmd, i, j, r = arc
    x0, y0, x1, y1 = start[0], start[1], end[0], end[1]
    if i or j or r is None:
        return (x0 + (i or 0.0), y0 + (j or 0.0))
    dx, dy = x1 - x0, y1 - y0
    d = math.hypot(dx, dy)
    if d == 0:
        return (x0, y0)
    h = math.sqrt(max(r * r - 0.25 * d * d, 0.0))
    s = -1.0 if (cmd == "G2") != (r < 0) else 1.0
    return (0.5 * (x0 + x1) - s * h * dy / d, 0.5 * (y0 + y1) + s * h * dx / d)


def arc_length(start: Point, end: Point, centre: tuple[float, float], cw: bool) -> float:
    """Length of the helix from start to end around centre (an arc ending where it starts is a full turn)."""
    cx, cy = centre
    r = math.hypot(start[0] - cx, start[1] - cy)
    a0 = math.atan2(start[1] - cy, start[0] - cx)
    a1 = math.atan2(end[1] - cy, end[0] - cx)
    sweep = ((a0 - a1) if cw else (a1 - a0)) % (2 * math.pi)
    if sweep == 0:
        sweep = 2 * math.pi
    return math.hypot(r * sweep, (end[2] or 0.0) - (start[2] or 0.0))
