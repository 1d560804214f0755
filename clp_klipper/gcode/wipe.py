"""The Z-shaped wipe: a single wall one line wide, drawn as a "Z" beside the part.

After each capture pause the nozzle has oozed; printing one stroke of the Z
re-primes it before the next layer (the paper's wiping tower). One stroke per
layer at that layer's Z and height, so the tower grows as tall as the part.

`plan_wipe` places the square once per file; `wipe_params` gives the WIPE_Z
line's parameters for one layer; `wipe_stroke_from_params` turns those
parameters into G-code. The Klipper macro WIPE_Z and the Marlin/simulated
hosts emit exactly that stroke from the same parameters, so it is pure and
depends on nothing but them.

Geometry of the square (origin X, Y = lower-left corner, side SIZE):

    A ───────── B        START=A: A → B → C → D every layer
          ╱              START=D: D → C → B → A every layer
        ╱                no START: odd layers A → B → C → D, even layers D → C → B → A
    C ───────── D

Placement. With the camera calibration, the square goes where the capture pose
is its stroke's start (the paper's "image capturing position" on the tower):
the nozzle waits over corner A (or D) while the camera, 40-56 mm away on the
head, sees the part; the stroke right after the capture wipes what oozed
meanwhile and ends at the corner nearer the part. That needs one capture pose
for every layer (the pose that centres the layers' union in the frame), on
the bed, and a square there clear of the part. Otherwise (no calibration, a
part wider than the view, a bed edge, no room) the square goes beside the
part's upper-right corner as before, and the plan says why (`reason`).
"""
from __future__ import annotations

import math
import re
from collections import Counter
from dataclasses import dataclass

import numpy as np

from ..errors import ClpError
from .lineparse import fmt
from .model import BBox, MachineState, PrintFile

WIPE_OBJECT = "clp_wipe"
BED_MARGIN = 1.0  # mm kept free at the bed edges


@dataclass(frozen=True)
class WipePlan:
    x: float                  # lower-left corner of the square (bed mm)
    y: float
    size: float               # side of the square (mm)
    side: str                 # where it sits relative to the part: "right", "top", "left", "bottom", "upper-right", ...
    width: float              # line width (mm)
    e_per_mm: float           # filament mm per mm of stroke at the file's nominal layer height
    f: float                  # stroke feedrate (mm/min)
    filament_area: float      # mm^2 (filament cross-section)
    layer_height: float       # nominal layer height the e_per_mm is for
    travel_f: float = 6000.0  # mm/min for the travel to the wipe
    retract: float = 0.0      # retraction before the travel (mm of filament), unretracted before the stroke
    retract_f: float = 2100.0
    lift: float = 0.6         # Z lift (mm) for the travel to the wipe
    clearance: float = 5.0
    object_bbox: BBox | None = None
    start: str | None = None  # "A" | "D": every stroke starts there (the capture pose); None: alternate
    capture_xy: tuple[float, float] | None = None   # the nozzle XY of every layer's capture (== the start corner)
    reason: str | None = None  # why the square is not at the capture pose (the fallback's cause)

    @property
    def at_capture(self) -> bool:
        return self.start is not None

    def start_xy(self, layer: int) -> tuple[float, float]:
        return stroke_points(self.x, self.y, self.size, layer, self.start)[0]

    def placement(self) -> str:
        """One line for `clp layers`, `clp prepare` and the preflight."""
        if self.at_capture:
            cx, cy = self.capture_xy or self.start_xy(1)
            return f"wipe at the capture pose: every stroke starts at X{fmt(cx)} Y{fmt(cy)} (corner {self.start})"
        return f"wipe beside the part ({self.side}), capture elsewhere: {self.reason or 'no reason given'}"

    @property
    def bbox(self) -> BBox:
        return (self.x, self.y, self.x + self.size, self.y + self.size)

    @property
    def stroke_length(self) -> float:
        return self.size * (2.0 + math.sqrt(2.0))

    def e_per_mm_at(self, height: float) -> float:
        return self.width * height / self.filament_area

    def polygon(self) -> list[tuple[float, float]]:
        x0, y0, x1, y1 = self.bbox
        h = self.width / 2.0
        return [(x0 - h, y0 - h), (x1 + h, y0 - h), (x1 + h, y1 + h), (x0 - h, y1 + h)]

    def as_dict(self) -> dict:
        return {"x": self.x, "y": self.y, "size": self.size, "side": self.side, "width": self.width,
                "e_per_mm": self.e_per_mm, "f": self.f, "bbox": list(self.bbox), "start": self.start,
                "capture_xy": list(self.capture_xy) if self.capture_xy else None, "reason": self.reason}


def union_bbox(pf: PrintFile) -> BBox:
    boxes = [l.bbox for l in pf.layers if l.bbox is not None]
    if not boxes:
        raise ClpError("the file has no printing moves: nothing to place a wipe beside")
    return (min(b[0] for b in boxes), min(b[1] for b in boxes), max(b[2] for b in boxes), max(b[3] for b in boxes))


def _candidates(u: BBox, s: float, c: float) -> list[tuple[str, float, float]]:
    ux0, uy0, ux1, uy1 = u
    return [("right", ux1 + c, uy1 - s), ("top", ux1 - s, uy1 + c), ("upper-right", ux1 + c, uy1 + c),
            ("left", ux0 - c - s, uy1 - s), ("bottom", ux1 - s, uy0 - c - s), ("upper-left", ux0 - c - s, uy1 + c),
            ("lower-right", ux1 + c, uy0 - c - s), ("lower-left", ux0 - c - s, uy0 - c - s),
            ("right-low", ux1 + c, uy0), ("top-left", ux0, uy1 + c), ("left-low", ux0 - c - s, uy0),
            ("bottom-left", ux0, uy0 - c - s)]


def _bed_bbox(bed) -> BBox | None:
    if bed is None:
        return None
    if hasattr(bed, "as_bbox"):
        return bed.as_bbox()
    b = tuple(float(v) for v in bed)
    return b[:4]  # type: ignore[return-value]


def _nominal_height(pf: PrintFile) -> float:
    hs = Counter(round(l.height, 4) for l in pf.layers if l.height > 0)
    return hs.most_common(1)[0][0] if hs else 0.2


def _print_defaults(pf: PrintFile) -> tuple[float, float, float, float]:
    """(stroke F, travel F, retract length, retract F) read from the file's first layers."""
    from .iron import retraction_defaults, travel_feedrate, layer_ops

    fs = [l.feedrates[0] for l in pf.layers[1:] if l.feedrates] or [l.feedrates[0] for l in pf.layers if l.feedrates]
    ops = []
    for lay in pf.layers[:3]:
        try:
            ops += layer_ops(pf, lay)[0]
        except ClpError:
            continue
    if not fs:
        fs = [o.f for o in ops if o.kind == "print" and o.f]
    # The layers' slowest printing speeds (external perimeters, usually); the median ignores the
    # minimum-layer-time slowdowns of a few small layers.
    f = min(max(float(np.median(fs)) if fs else 1200.0, 300.0), 3600.0)
    r, rf = retraction_defaults(ops)
    return f, travel_feedrate(ops), r, rf


def _square_ok(x: float, y: float, size: float, w: float, u: BBox, bb: BBox | None, clearance: float) -> str | None:
    """None when the square at (x, y) lies inside the bed (less the margin) and `clearance`
    from the part's bounding box; else what is wrong."""
    x0, y0, x1, y1 = x - w / 2, y - w / 2, x + size + w / 2, y + size + w / 2
    if bb is not None and not (bb[0] + BED_MARGIN <= x0 and x1 <= bb[2] - BED_MARGIN
                               and bb[1] + BED_MARGIN <= y0 and y1 <= bb[3] - BED_MARGIN):
        return "off the bed"
    c_eff = clearance - 1e-6
    # Keep `clearance` between the wall's edge and the part's bounding box.
    if x1 > u[0] - c_eff and x0 < u[2] + c_eff and y1 > u[1] - c_eff and y0 < u[3] + c_eff:
        return f"within {fmt(clearance)} mm of the part"
    return None


def capture_boxes(pf: PrintFile) -> list[BBox]:
    """Per layer, the box the camera must see (the external perimeters' extent, as the
    controller frames it; the layer's box when it has no loops)."""
    out = []
    for lay in pf.layers:
        pts = [lp.points for lp in lay.loops if len(lp.points) >= 3]
        if pts:
            a = np.vstack(pts)
            out.append((float(a[:, 0].min()), float(a[:, 1].min()), float(a[:, 0].max()), float(a[:, 1].max())))
    return out


def _at_capture(pf: PrintFile, u: BBox, size: float, w: float, bb: BBox | None, clearance: float, camera, lift: float,
                bed) -> tuple[tuple[str, float, float, tuple[float, float]] | None, str | None]:
    """(("A" | "D", x, y, capture xy), None) for a square whose stroke starts at the capture pose, else (None, why)."""
    try:
        # the camera model is passed in (gcode sits below vision and imports none of it)
        xy, why = camera.capture_pose_for(capture_boxes(pf), bb, lift)
    except ValueError as exc:
        return None, f"no capture pose from this calibration ({exc})"
    if xy is None:
        return None, why
    px, py = xy
    fits = []
    problems = []
    # A is the square's upper-left corner (the stroke runs A-B-C-D), D its lower-right (D-C-B-A).
    for start, x, y, end in (("A", px, py - size, (px + size, py - size)), ("D", px - size, py, (px - size, py + size))):
        bad = _square_ok(x, y, size, w, u, bb, clearance)
        if bad is None:
            fits.append((math.hypot(end[0] - (u[0] + u[2]) / 2, end[1] - (u[1] + u[3]) / 2), start, x, y))
        else:
            problems.append(bad)
    if not fits:
        return None, (f"a {fmt(size)} mm square starting at the capture pose X{fmt(px)} Y{fmt(py)} would be "
                      + " / ".join(dict.fromkeys(problems)))
    _, start, x, y = min(fits)   # the stroke ends nearer the part, where the next layer goes on
    return (start, x, y, (px, py)), None


def plan_wipe(pf: PrintFile, size: float = 20.0, clearance: float = 5.0, bed=None, speed: float | None = None,
              width: float | None = None, camera=None, lift: float = 1.0) -> WipePlan:
    """Place the wipe square: with `camera` (the head camera's CameraModel) so that every
    layer's capture pose is its stroke's start; else, or when the geometry does not allow it,
    beside the part's upper-right corner (another free side if needed), with the reason."""
    if not (1.0 <= size <= 200.0):
        raise ClpError(f"wipe size must be between 1 and 200 mm, got {size}")
    if not (0.0 <= clearance <= 100.0):
        raise ClpError(f"wipe clearance must be between 0 and 100 mm, got {clearance}")
    u = union_bbox(pf)
    w = width or pf.line_width or round(pf.nozzle_diameter * 1.125, 3)
    if not (0.05 <= w <= 3.0):
        raise ClpError(f"wipe line width must be between 0.05 and 3 mm, got {w}")
    bb = _bed_bbox(bed if bed is not None else pf.bed)
    area = math.pi * (pf.filament_diameter / 2.0) ** 2
    h = _nominal_height(pf)
    f, tf, r, rf = _print_defaults(pf)
    if speed is not None:
        if not (60.0 <= speed <= 30000.0):
            raise ClpError(f"wipe speed must be between 60 and 30000 mm/min, got {speed}")
        f = speed
    common = dict(size=size, width=w, e_per_mm=w * h / area, f=f, filament_area=area, layer_height=h, travel_f=tf,
                  retract=r, retract_f=rf, lift=0.6, clearance=clearance, object_bbox=u)
    reason = "no camera calibration given (clp prepare --calibration CAL.yaml places it at the capture pose)"
    if camera is not None:
        hit, reason = _at_capture(pf, u, size, w, bb, clearance, camera, lift, bed)
        if hit is not None:
            start, x, y, cxy = hit
            return WipePlan(round(x, 3), round(y, 3), side="capture", start=start, capture_xy=cxy, **common)
    for side, x, y in _candidates(u, size, clearance + w / 2.0):
        if _square_ok(x, y, size, w, u, bb, clearance) is None:
            return WipePlan(round(x, 3), round(y, 3), side=side, reason=reason, **common)
    raise ClpError(f"no room for a {fmt(size)} mm wipe with {fmt(clearance)} mm clearance beside the part "
                   f"(bbox {', '.join(fmt(v) for v in u)}) on this bed: use a smaller --wipe-size")


def wipe_params(plan: WipePlan, layer: int, z: float, height: float, state: MachineState | None = None) -> dict[str, str]:
    """The WIPE_Z parameters for one layer, in order; `state` = the main print's state at that point."""
    p = {"LAYER": str(layer), "Z": fmt(z, 4), "HEIGHT": fmt(height, 4), "X": fmt(plan.x), "Y": fmt(plan.y),
         "SIZE": fmt(plan.size), "WIDTH": fmt(plan.width, 4), "E_PER_MM": fmt(plan.e_per_mm_at(height), 6),
         "F": fmt(plan.f, 1), "TRAVEL_F": fmt(plan.travel_f, 1), "RETRACT": fmt(plan.retract, 4),
         "RETRACT_F": fmt(plan.retract_f, 1), "LIFT": fmt(plan.lift)}
    if plan.start:
        p["START"] = plan.start
    if state is not None:
        p["ABS_E"] = "1" if state.absolute_e else "0"
        if state.absolute_e:
            p["E"] = fmt(state.e, 5)
        if state.f is not None:
            p["RESTORE_F"] = fmt(state.f, 3)
    return p


def wipe_line(params: dict[str, str]) -> str:
    return "WIPE_Z " + " ".join(f"{k}={v}" for k, v in params.items())


def stroke_points(x: float, y: float, size: float, layer: int, start: str | None = None) -> list[tuple[float, float]]:
    a, b, c, d = (x, y + size), (x + size, y + size), (x, y), (x + size, y)
    if start:
        return [a, b, c, d] if start == "A" else [d, c, b, a]
    return [a, b, c, d] if layer % 2 == 1 else [d, c, b, a]


def params_start(params: dict) -> tuple[float, float] | None:
    """Where the stroke of WIPE_Z's parameters starts, when they name a START corner (the capture pose)."""
    p = {str(k).upper(): v for k, v in params.items()}
    start = str(p.get("START", "")).upper()
    if start not in ("A", "D"):
        return None
    try:
        x, y, size, layer = float(p["X"]), float(p["Y"]), float(p["SIZE"]), int(float(p.get("LAYER", 1)))
    except (KeyError, TypeError, ValueError):
        return None
    return stroke_points(x, y, size, layer, start)[0]


_WIPE_LINE = re.compile(rb"^[ \t]*WIPE_Z[ \t]+([^\r\n;]*)", re.M | re.I)


def file_wipe_starts(data: bytes) -> dict[int, tuple[float, float]]:
    """Per layer, where a prepared file's WIPE_Z stroke starts when its line names a START
    corner (the layer's capture pose): what a host needs to capture there and stay."""
    out: dict[int, tuple[float, float]] = {}
    for m in _WIPE_LINE.finditer(data):
        words = m.group(1).decode("ascii", "replace").split()
        params = dict(w.split("=", 1) for w in words if "=" in w)
        xy = params_start(params)
        if xy is not None:
            try:
                out[int(float(params.get("LAYER", 0)))] = xy
            except ValueError:
                continue
    return out


def wipe_stroke_from_params(params: dict) -> str:
    """One stroke of the Z from WIPE_Z's parameters (strings or numbers) — the G-code every host emits."""
    p = {k.upper(): v for k, v in params.items()}

    def num(k: str, default: float | None = None) -> float:
        if k not in p:
            if default is None:
                raise ClpError(f"WIPE_Z needs {k}=")
            return default
        try:
            return float(p[k])
        except (TypeError, ValueError):
            raise ClpError(f"WIPE_Z {k}={p[k]!r} is not a number") from None

    layer, z, x, y, size = int(num("LAYER")), num("Z"), num("X"), num("Y"), num("SIZE")
    epm, f = num("E_PER_MM"), num("F")
    tf, r, rf, lift = num("TRAVEL_F", 6000.0), num("RETRACT", 0.0), num("RETRACT_F", 2100.0), num("LIFT", 0.6)
    if size <= 0 or epm < 0 or f <= 0 or tf <= 0 or rf <= 0 or r < 0 or lift < 0:
        raise ClpError("WIPE_Z: SIZE, F, TRAVEL_F, RETRACT_F must be > 0 and E_PER_MM, RETRACT, LIFT >= 0")
    start = str(p.get("START", "")).upper() or None
    if start not in (None, "A", "D"):
        raise ClpError(f"WIPE_Z START={p['START']!r}: must be A or D (the corner the stroke starts at)")
    pts = stroke_points(x, y, size, layer, start)
    out = [f"; clp wipe layer {layer}", "G90", "M83"]
    if r > 0:
        out.append(f"G1 E{fmt(-r, 5)} F{fmt(rf, 1)}")
    out.append(f"G1 Z{fmt(z + lift, 4)} F{fmt(tf, 1)}")
    out.append(f"G1 X{fmt(pts[0][0])} Y{fmt(pts[0][1])} F{fmt(tf, 1)}")
    out.append(f"G1 Z{fmt(z, 4)} F{fmt(tf, 1)}")
    if r > 0:
        out.append(f"G1 E{fmt(r, 5)} F{fmt(rf, 1)}")
    for (ax, ay), (bx, by) in zip(pts, pts[1:]):
        out.append(f"G1 X{fmt(bx)} Y{fmt(by)} E{fmt(math.hypot(bx - ax, by - ay) * epm, 5)} F{fmt(f, 1)}")
    if p.get("ABS_E") in ("1", 1, True):
        out.append("M82")
        out.append(f"G92 E{fmt(num('E'), 5)}")
    if "RESTORE_F" in p:
        out.append(f"G1 F{fmt(num('RESTORE_F'), 3)}")
    return "\n".join(out) + "\n"


def wipe_stroke_gcode(plan: WipePlan, layer: int, z: float, height: float, state: MachineState | None = None) -> str:
    """The stroke for one layer at its Z and height (what WIPE_Z with these parameters prints)."""
    return wipe_stroke_from_params(wipe_params(plan, layer, z, height, state))
