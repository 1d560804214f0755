"""The calibration target's G-code: the squares printed on the bed, then (optionally) a visit to every capture pose.

`target_gcode(spec, bed, ...)` writes the file `clp calibrate extrinsics target` prints. The
target itself (`vision.calibrate.TargetSpec`) is read only through its geometry (features,
half sizes, bounding box, layers), so this module needs nothing from vision.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from ..errors import CalibrationError


if TYPE_CHECKING:   # typing only: gcode does not import vision
    from ..vision.calibrate.target import TargetSpec

Pose = tuple[float, float, float]  # nozzle X, Y, Z in the G-code frame (mm)


@dataclass
class PrintSettings:
    hotend: float = 210.0
    bed_temp: float = 60.0
    filament: float = 1.75
    speed: float = 20.0            # mm/s, printing
    travel: float = 120.0          # mm/s
    z_speed: float = 10.0          # mm/s
    retract: float = 0.8           # mm
    retract_speed: float = 35.0    # mm/s
    hop: float = 0.4               # mm, Z lift for travels
    flow: float = 1.0
    flavor: str = "marlin"         # "klipper" | "marlin": how a pause is written
    start_gcode: str | None = None
    end_gcode: str | None = None
    motors_on_min: float = 30.0    # idle timeout after the print (minutes): time to capture without re-homing


def _square_rings(cx: float, cy: float, half: float, w: float) -> list[np.ndarray]:
    """Concentric square paths from the outside in (the outer edge sits exactly at `half`)."""
    rings = []
    a = half - w / 2
    while a >= w / 2 - 1e-9:
        rings.append(np.array([[cx - a, cy - a], [cx + a, cy - a], [cx + a, cy + a], [cx - a, cy + a], [cx - a, cy - a]]))
        a -= w
    a_in = a + w - w / 2  # half-width of the hole left inside the last ring
    if a_in > 0.1 * w:
        r = max(a_in - w / 2, a_in / 2)   # a short line fills the hole the rings leave
        rings.append(np.array([[cx - r, cy], [cx + r, cy]]))
    return rings


def _fmt(v: float) -> str:
    s = f"{v:.3f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def check_target_on_bed(spec: TargetSpec, bed: tuple[float, float, float, float]) -> None:
    """The target inside the bed, clear of the prime line along the front edge."""
    xmin, ymin, xmax, ymax = bed
    bx = spec.bbox()
    if bx[0] < xmin + 2 or bx[1] < ymin + 10 or bx[2] > xmax - 2 or bx[3] > ymax - 2:
        raise CalibrationError(f"the target ({bx[0]:.1f},{bx[1]:.1f})-({bx[2]:.1f},{bx[3]:.1f}) does not fit on the bed "
                               f"{tuple(bed)}: move it with --center or give the right --bed")


def target_gcode(spec: TargetSpec, bed: tuple[float, float, float, float], settings: PrintSettings | None = None,
                 poses: Sequence[Pose] = (), visit: str = "none", dwell_s: float = 3.0) -> str:
    """G-code that prints the target (absolute XYZ, relative E, balanced retractions).

    With visit = "dwell" or "pause" the file then moves to every capture pose
    (heaters off first; Z first up, then XY, never down into the print) and
    waits there (G4) or pauses (Klipper PAUSE / Marlin M0) for the user to capture.
    """
    s = settings or PrintSettings()
    xmin, ymin, xmax, ymax = bed
    check_target_on_bed(spec, bed)
    prime_y = ymin + 5.0
    for i, p in enumerate(poses):
        if not (xmin <= p[0] <= xmax and ymin <= p[1] <= ymax) or p[2] < spec.z_top + 1.0:
            raise CalibrationError(f"capture pose {i + 1} {tuple(round(v, 2) for v in p)} is outside the bed or too low")
    w = 1.125 * spec.nozzle
    e_per_mm = w * spec.layer_height / (math.pi * (s.filament / 2) ** 2) * s.flow
    F, Ft, Fz, Fr = s.speed * 60, s.travel * 60, s.z_speed * 60, s.retract_speed * 60
    out: list[str] = [
        "; clp calibration target (clp calibrate extrinsics target)",
        f"; {spec.cols}x{spec.rows} squares of {_fmt(spec.square_mm)} mm, pitch {_fmt(spec.pitch_mm)} mm, feature (0,0) at "
        f"X{_fmt(spec.origin[0])} Y{_fmt(spec.origin[1])}, marker square at grid {spec.marker}",
        f"; {spec.layers} layer(s) of {_fmt(spec.layer_height)} mm, top at Z{_fmt(spec.z_top)}, nozzle {_fmt(spec.nozzle)} mm",
    ]
    if s.start_gcode is not None:
        out += ["; start G-code (user)", s.start_gcode.rstrip("\n")]
    else:
        out += [f"M140 S{_fmt(s.bed_temp)}", f"M104 S{_fmt(s.hotend)}", "G28", f"M190 S{_fmt(s.bed_temp)}", f"M109 S{_fmt(s.hotend)}"]
    out += ["G90", "M83", "G92 E0", f"G1 Z{_fmt(spec.z_top + 5)} F{_fmt(Fz)}"]
    # prime line along the front edge, clear of the target
    px0, px1 = xmin + 5.0, min(xmin + 65.0, xmax - 5.0)
    out += [f"G1 X{_fmt(px0)} Y{_fmt(prime_y)} F{_fmt(Ft)}", f"G1 Z{_fmt(spec.layer_height)} F{_fmt(Fz)}",
            f"G1 X{_fmt(px1)} E{_fmt((px1 - px0) * e_per_mm * 1.5)} F{_fmt(F)}",
            f"G1 E-{_fmt(s.retract)} F{_fmt(Fr)}", f"G1 Z{_fmt(spec.layer_height + s.hop)} F{_fmt(Fz)}"]
    half = spec.half_sizes()
    for layer in range(1, spec.layers + 1):
        z = layer * spec.layer_height
        out += [";LAYER_CHANGE", f";Z:{_fmt(z)}", f";HEIGHT:{_fmt(spec.layer_height)}"]
        for k, (c, hs) in enumerate(zip(spec.features(), half)):
            rings = _square_rings(c[0], c[1], hs, w)
            start = rings[0][0]
            out += [f"; square {k}", f"G1 Z{_fmt(z + s.hop)} F{_fmt(Fz)}", f"G1 X{_fmt(start[0])} Y{_fmt(start[1])} F{_fmt(Ft)}",
                    f"G1 Z{_fmt(z)} F{_fmt(Fz)}", f"G1 E{_fmt(s.retract)} F{_fmt(Fr)}", ";TYPE:External perimeter"]
            pos = start
            for n, ring in enumerate(rings):
                if n == 1:
                    out.append(";TYPE:Solid infill")
                for p in ring if n == 0 else np.vstack([ring[:1], ring]):
                    d = float(np.hypot(*(p - pos)))
                    if d > 1e-6:
                        out.append(f"G1 X{_fmt(p[0])} Y{_fmt(p[1])} E{d * e_per_mm:.5f} F{_fmt(F)}")
                    pos = p
            out += [f"G1 E-{_fmt(s.retract)} F{_fmt(Fr)}"]
        out += [f"G1 Z{_fmt(z + s.hop)} F{_fmt(Fz)}"]
    # the last retraction is balanced at the end (after heaters are off, over the prime line)
    safe_z = max([spec.z_top + 10.0] + [p[2] for p in poses])
    out += ["; target done", "M104 S0", "M140 S0", f"G1 Z{_fmt(safe_z)} F{_fmt(Fz)}"]
    if s.motors_on_min > 0:   # push the motors' idle timeout out: time to capture without homing again
        secs = int(round(s.motors_on_min * 60))
        out.append(f"SET_IDLE_TIMEOUT TIMEOUT={secs}" if s.flavor == "klipper" else f"M84 S{secs} ; stepper idle timeout only")
    if visit != "none" and poses:
        out.append("; capture poses (clp calibrate extrinsics solve takes the images in this order)")
        for i, p in enumerate(poses, 1):
            out += [f"; pose {i}", f"G1 Z{_fmt(safe_z)} F{_fmt(Fz)}", f"G1 X{_fmt(p[0])} Y{_fmt(p[1])} F{_fmt(Ft)}",
                    f"G1 Z{_fmt(p[2])} F{_fmt(Fz)}", "M400", f"M117 clp pose {i}/{len(poses)}"]
            if visit == "pause":
                out.append("PAUSE" if s.flavor == "klipper" else "M0 capture, then continue")
            else:
                out.append(f"G4 P{int(round(dwell_s * 1000))}")
        out.append(f"G1 Z{_fmt(safe_z)} F{_fmt(Fz)}")
    out += [f"G1 X{_fmt(px0)} Y{_fmt(prime_y)} F{_fmt(Ft)}", f"G1 E{_fmt(s.retract)} F{_fmt(Fr)}", "G92 E0"]
    if s.end_gcode is not None:
        out += ["; end G-code (user)", s.end_gcode.rstrip("\n")]
    out.append("; motors stay enabled so the capture poses keep their meaning")
    return "\n".join(out) + "\n"
