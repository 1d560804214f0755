"""The simulated printer and camera: the closed loop with no hardware.

    result = simulate(pf, preset="medium", seed=1, mode="closed", report_dir=None)   # -> dict
    result = await run_simulation(pf, ...)                                           # the same, async

* `SimPrinter` implements the Printer port. It "prints" each layer of the file
  logically (position, modes and E from the layer index, time from the layer's
  estimate) and executes whatever the controller sends line by line through
  `gcode.machine.Machine` in the index's flavour (`SimMachine`): position, modes,
  E and a motion time with an acceleration model (G4 dwells count). Ironing (extruding moves at the current layer's Z) takes
  the time of its moves calibrated to the layer's own estimate, so a pass at
  60 % speed takes about 1/0.6 of the layer. It keeps a clock (`clock()`,
  simulated seconds) and records safety violations (outside the bed, Z below the
  layer) that tests check.
* `DefectModel` puts random holes and gaps on each layer's external perimeters.
  Under-extrusion comes in episodes (a layer is either fine, with a few
  background defects, or bad, with many): the episode rate, the defects per
  episode and their size grow from preset good to poor (the paper's settings,
  layer height 0.1 / 0.2 / 0.3 mm). Each ironing pass seals each defect it passes
  over with a probability (lower for poor, as the paper found) and adds a small
  bulge to the part's height. Defects never sealed stay in the part: the
  simulator's stand-in for leakage. Seeded: the same seed gives the same defects
  whatever the mode, so open and closed loop compare like for like.
* `SimCamera` implements the Camera port: renders the layer as the head camera
  sees it from where the printer is, with the layer's open defects, by the
  vision core's renderer. Fault injection: `faults={layer: "none" | "black" |
  "timeout" | "error" | "small"}`; `offset_mm`: the camera sits that far off its
  calibration (a slipped mount), which the outline registration measures.
"""
from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

from ..control.policy import Policy
from ..control.ports import BedLimits, LayerContext, PrinterState
from ..errors import CameraError, PrinterError
from ..gcode.machine import INDEX_FLAVOUR, MOTION, Machine, Step, arc_length
from ..gcode.model import Layer, PrintFile
from ..vision.camera import CameraModel, look_down_T_CN

CAPTURE_LATENCY_S = 0.1   # a still from a USB camera once the settle is over (exposure + transfer)
SIM_PX_PER_MM = 25.0      # the simulated head camera's resolution on the layer (the paper's: 35.8; rendering cost ~ px^2)


# ------------------------------------------------------------------ presets
@dataclass(frozen=True)
class Preset:
    name: str
    layer_height: float
    episode_rate: float        # probability that a layer is under-extruded (an episode)
    episode_defects: float     # mean defects in an episode layer (Poisson)
    background: float          # mean defects in any layer (Poisson)
    size_mm: tuple[float, float]  # defect size range (hole diameter / gap width)
    gap_fraction: float        # share of defects that are gaps along the wall (else round holes)
    seal_prob: float           # an ironing pass seals a defect it passes over
    bulge_mm: float            # height added to the part by one ironing pass


PRESETS: dict[str, Preset] = {
    "good": Preset("good", 0.1, 0.12, 4.0, 0.25, (0.35, 0.8), 0.3, 0.92, 0.0015),
    "medium": Preset("medium", 0.2, 0.32, 5.0, 0.45, (0.4, 1.1), 0.4, 0.82, 0.0025),
    "poor": Preset("poor", 0.3, 0.62, 6.0, 0.6, (0.5, 1.5), 0.5, 0.65, 0.0035),
}


def preset(name: str) -> Preset:
    from ..errors import ClpError
    if name not in PRESETS:
        raise ClpError(f"no preset {name!r}: use one of {', '.join(PRESETS)}")
    return PRESETS[name]


# ------------------------------------------------------------------ defects
@dataclass
class Defect:
    id: int
    layer: int
    x: float
    y: float
    kind: str                  # "hole" | "gap"
    size: float                # diameter (hole) or width (gap), mm
    length: float              # along the wall (gap), mm; == size for a hole
    angle: float               # wall direction, radians
    sealed: bool = False

    @property
    def area_mm2(self) -> float:
        return math.pi * self.size ** 2 / 4 if self.kind == "hole" else self.size * self.length

    def truth(self) -> dict:
        return {"id": self.id, "x_mm": round(self.x, 3), "y_mm": round(self.y, 3), "kind": self.kind,
                "size_mm": round(self.size, 3), "length_mm": round(self.length, 3),
                "angle_deg": round(math.degrees(self.angle), 1), "area_mm2": round(self.area_mm2, 4)}


class DefectModel:
    def __init__(self, pf: PrintFile, preset: Preset, seed: int = 0, line_width: float | None = None):
        self.pf = pf
        self.preset = preset
        self.seed = int(seed)
        self.line_width = line_width or pf.line_width or 0.45
        self.by_layer: dict[int, list[Defect]] = {}
        self.bulge_mm = 0.0
        self.iron_passes = 0
        self._next_id = 0

    def inject(self, layer: Layer) -> list[Defect]:
        """The layer's defects (deterministic in seed and layer index)."""
        if layer.index in self.by_layer:
            return self.by_layer[layer.index]
        rng = np.random.default_rng([self.seed, layer.index, 1])
        p = self.preset
        loops = [lp.points for lp in layer.loops if len(lp.points) >= 3]
        n = int(rng.poisson(p.background))
        if rng.random() < p.episode_rate:
            n += int(rng.poisson(p.episode_defects))
        out = []
        walls = _wall_strokes(self.pf, layer, loops) if n and loops else None
        for _ in range(n if walls is not None and len(walls) else 0):
            x, y, ang = _point_on_strokes(walls, rng)
            size = float(rng.uniform(*p.size_mm))
            if rng.random() < p.gap_fraction:
                # a gap: extrusion missing along the line for `length`, the line's width across
                kind, length = "gap", size * float(rng.uniform(1.5, 3.5))
                size = self.line_width
            else:
                kind, length = "hole", size
            out.append(Defect(self._next_id, layer.index, x, y, kind, size, length, ang))
            self._next_id += 1
        self.by_layer[layer.index] = out
        return out

    def open_defects(self, layer_index: int) -> list[Defect]:
        return [d for d in self.by_layer.get(layer_index, []) if not d.sealed]

    def iron(self, layer_index: int, segments: np.ndarray, pass_no: int) -> int:
        """One ironing pass over `segments` ((N, 4) x0 y0 x1 y1): seal what it passes over."""
        rng = np.random.default_rng([self.seed, layer_index, 2, pass_no])
        self.iron_passes += 1
        self.bulge_mm += self.preset.bulge_mm
        sealed = 0
        reach = self.line_width
        for d in self.by_layer.get(layer_index, []):
            draw = rng.random()  # drawn for every defect, sealed or not: same stream whatever happened before
            if d.sealed or len(segments) == 0:
                continue
            if _dist_to_segments(d.x, d.y, segments) <= reach + d.length / 2 and draw < self.preset.seal_prob:
                d.sealed = True
                sealed += 1
        return sealed

    @property
    def injected(self) -> int:
        return sum(len(v) for v in self.by_layer.values())

    @property
    def remaining(self) -> int:
        return sum(1 for v in self.by_layer.values() for d in v if not d.sealed)


def _wall_strokes(pf: PrintFile, layer: Layer, loops: list[np.ndarray], near: tuple[float, float] = (0.2, 1.4)) -> np.ndarray:
    """The layer's extrusion moves that make its walls: (N, 4) segments whose middle lies
    `near` mm from an external-perimeter loop (inside the wall, past the detector's margin
    along the outline: leaks go through walls)."""
    st = layer_strokes(pf, layer).extruding()
    seg = np.column_stack([st.x0, st.y0, st.x1, st.y1]).astype(float)
    if len(seg) == 0:
        return seg
    loop_seg = np.vstack([np.column_stack([lp, np.roll(lp, -1, axis=0)]) for lp in loops])
    mid = (seg[:, :2] + seg[:, 2:]) / 2
    d = _dist_points_to_segments(mid, loop_seg)
    keep = (d >= near[0]) & (d <= near[1]) & (np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]) > 0.2)
    return seg[keep]


def _point_on_strokes(seg: np.ndarray, rng) -> tuple[float, float, float]:
    """A random point on the segments, uniform in length, with the segment's direction."""
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    k = int(rng.choice(len(seg), p=length / length.sum()))
    t = float(rng.uniform(0.1, 0.9))
    x0, y0, x1, y1 = seg[k]
    return x0 + t * (x1 - x0), y0 + t * (y1 - y0), math.atan2(y1 - y0, x1 - x0)


def _dist_points_to_segments(p: np.ndarray, seg: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Distance of each point (N, 2) to the nearest of the segments (M, 4)."""
    a, ab = seg[None, :, :2], (seg[:, 2:] - seg[:, :2])[None]
    den = np.maximum((ab * ab).sum(axis=2), 1e-12)
    out = np.empty(len(p))
    for k in range(0, len(p), chunk):
        q = p[k:k + chunk, None, :]
        t = np.clip(((q - a) * ab).sum(axis=2) / den, 0, 1)
        near = a + ab * t[..., None]
        out[k:k + chunk] = np.sqrt(((near - q) ** 2).sum(axis=2)).min(axis=1)
    return out


def _dist_to_segments(x: float, y: float, seg: np.ndarray) -> float:
    a, b = seg[:, :2], seg[:, 2:]
    ab = b - a
    ap = np.array([x, y]) - a
    den = np.maximum((ab * ab).sum(axis=1), 1e-12)
    t = np.clip((ap * ab).sum(axis=1) / den, 0, 1)
    q = a + ab * t[:, None]
    return float(np.min(np.hypot(q[:, 0] - x, q[:, 1] - y)))


# ------------------------------------------------------------------ motion
@dataclass
class _Motion:
    """The executed effect of a G-code block."""
    time_s: float = 0.0        # with the acceleration model
    plain_s: float = 0.0       # distance / feedrate only (for calibrating to the layer estimate)
    print_plain_s: float = 0.0  # the extruding moves' plain time (what the layer's estimate calibrates)
    stop_go_s: float = 0.0     # travels, hops and filament-only moves, each from rest to rest
    dwell_s: float = 0.0
    segments: list = field(default_factory=list)   # extruding XY moves (x0 y0 x1 y1) with their z
    zs: list = field(default_factory=list)
    lines: int = 0


class SimMachine(Machine):
    """The simulated printer's motion: `gcode.machine.Machine` (the index's flavour, so its
    states compare with the layer's) plus an acceleration model for the time of what it ran."""

    def __init__(self, accel: float = 1500.0, max_speed: float = 200.0, max_z_speed: float = 15.0,
                 max_z_accel: float = 200.0):
        super().__init__(0.0, 0.0, 0.0, 0.0, 1800.0, flavour=INDEX_FLAVOUR)
        self.accel = accel
        self.max_speed = max_speed
        # Z is slow on a printer (Klipper's max_z_velocity / max_z_accel): hops cost their time
        self.max_z_speed = max_z_speed
        self.max_z_accel = max_z_accel

    def set_state(self, st) -> None:
        """The machine as the file leaves it (axes the file never set keep their place)."""
        self.pos = (st.x if st.x is not None else self.x, st.y if st.y is not None else self.y,
                    st.z if st.z is not None else self.z)
        self.e = st.e
        self.f = st.f or self.f
        self.abs_xyz = st.absolute_xyz
        self.m83 = not st.absolute_e

    def run(self, text: str, check: Callable[[list, list, bool], None] | None = None) -> _Motion:
        m = _Motion()
        for raw in text.splitlines():
            step = self.apply(raw)
            if step is None:
                continue
            m.lines += 1
            c = step.command
            if c in MOTION:
                self._timed(step, m, check)
            elif c == "G4":
                p, s = step.line.get("P"), step.line.get("S")
                d = p / 1000.0 if p else s if s else 0.0
                m.dwell_s += d
                m.time_s += d
        return m

    def _timed(self, step: Step, m: _Motion, check) -> None:
        old, new = list(step.start), list(step.end)
        dist = math.dist(old, new)
        if step.centre is not None:
            dist = arc_length(old, new, step.centre, step.command == "G2") or dist
        extruding = step.de > 0 and math.hypot(new[0] - old[0], new[1] - old[1]) > 0
        if check is not None:
            check(old, new, extruding)
        v = min(max(self.f, 1.0) / 60.0, self.max_speed)
        if dist <= 0:
            if step.de:        # a retraction or a prime: the head waits for the filament
                m.stop_go_s += _trapezoid(abs(step.de), v, self.accel)
            return
        m.plain_s += dist / v
        a = self.accel
        dz = abs(new[2] - old[2])
        if dz > 1e-9:              # as Klipper limits a move with Z: its Z part within the Z limits
            v, a = min(v, self.max_z_speed * dist / dz), min(a, self.max_z_accel * dist / dz)
        t = _trapezoid(dist, v, a)
        m.time_s += t
        if extruding:
            m.print_plain_s += dist / v
        else:
            m.stop_go_s += t
        if extruding:
            m.segments.append((old[0], old[1], new[0], new[1]))
            m.zs.append(new[2])


def _trapezoid(d: float, v: float, a: float) -> float:
    """Time of a move from rest to rest (no junction speed: a conservative estimate)."""
    if d >= v * v / a:
        return d / v + v / a
    return 2.0 * math.sqrt(d / a)


# ------------------------------------------------------------------ printer
class SimPrinter:
    """The Printer port over a logical machine and the defect model."""

    def __init__(self, pf: PrintFile, model: DefectModel | None = None, bed: BedLimits | None = None,
                 faults: dict[int, str] | None = None, accel: float = 1500.0):
        self.pf = pf
        self.model = model
        self.bed = bed or (BedLimits(pf.bed[0], pf.bed[1], pf.bed[2], pf.bed[3]) if pf.bed else BedLimits())
        self.faults = dict(faults or {})
        self.m = SimMachine(accel=accel)
        self.clock_s = 0.0
        self.layer: Layer | None = None
        self.status = "printing"
        self.sent: list[str] = []
        self.corrections: list[dict] = []   # every ironing block received: {"layer", "segments", "time_s", "sealed"}
        self.notices: list[str] = []
        self.handed_over: list[str] = []
        self.keepalives = 0
        self.resumes = 0
        self.violations: list[str] = []
        self._plain_cache: dict[int, float] = {}
        self.wipes: list[dict] = []          # per wipe stroke run: {"layer", "travel_s", "stroke_s", "next_travel_s"}

    # the controller's clock (simulated seconds)
    def clock(self) -> float:
        return self.clock_s

    def print_layer(self, layer: Layer) -> None:
        """The file's own layer, printed: time from the estimate, state from the index.
        Whatever ran since the previous layer must have left the machine as that layer did."""
        if self.layer is not None and self.status == "printing":
            self._check_restored(self.layer.end_state)
        self.layer = layer
        self.clock_s += layer.time_s
        self.m.set_state(layer.end_state)
        if self.model is not None:
            self.model.inject(layer)

    def run_wipe(self, gcode: str, layer: Layer, nxt: Layer | None, travel_f: float) -> dict:
        """The layer's wipe stroke (WIPE_Z's G-code), from wherever the controller left the
        nozzle, timed with the motion model: its travel (up to the first extruding move) and
        its stroke apart, plus what the next layer's first travel costs more (or less) from the
        stroke's end than from the layer's end (its estimate assumes the layer's end). Then the
        nozzle is put back at the layer's end, logically, for the next layer's estimate."""
        lines = gcode.splitlines()
        k = next((i for i, ln in enumerate(lines) if ln.startswith("G1 X") and " E" in ln), len(lines))
        travel = self.m.run("\n".join(lines[:k]), self._check)
        stroke = self.m.run("\n".join(lines[k:]), self._check)
        delta = 0.0
        end = layer.end_state
        if nxt is not None and end.x is not None and end.y is not None:
            mv = cached_moves(self.pf, nxt)
            if len(mv):
                nx, ny = float(mv.x1[0]), float(mv.y1[0])
                v = min(travel_f / 60.0, self.m.max_speed)
                d_w = math.hypot(nx - self.m.pos[0], ny - self.m.pos[1])
                d_e = math.hypot(nx - end.x, ny - end.y)
                delta = (_trapezoid(d_w, v, self.m.accel) if d_w > 0 else 0.0) - (_trapezoid(d_e, v, self.m.accel) if d_e > 0 else 0.0)
        rec = {"layer": layer.index, "travel_s": travel.time_s, "stroke_s": stroke.time_s, "next_travel_s": delta}
        self.wipes.append(rec)
        self.clock_s += travel.time_s + stroke.time_s + delta
        self.m.pos = [end.x if end.x is not None else self.m.pos[0], end.y if end.y is not None else self.m.pos[1],
                      end.z if end.z is not None else self.m.pos[2]]
        return rec

    def resume(self) -> None:
        """The user resumes a print handed to them (only a person calls this)."""
        self.resumes += 1
        self.status = "printing"

    # ---- the port ------------------------------------------------------
    async def send(self, gcode: str, timeout: float) -> None:
        if self.status in ("paused", "cancelled", "error"):
            raise PrinterError(f"printer is {self.status}")
        idx = self.layer.index if self.layer else 0
        if self.faults.get(idx) == "error":
            raise PrinterError("simulated printer error (fault injection)")
        self.sent.append(gcode)
        zl = self.layer.z if self.layer else 0.0
        start_pos = list(self.m.pos)
        motion = self.m.run(gcode, self._check)
        ironing = [s for s, z in zip(motion.segments, motion.zs) if abs(z - zl) < 0.05]
        t = motion.time_s
        if ironing and self.layer is not None:
            # printing moves calibrated to the layer's own estimate; travels, hops and
            # retractions stop and start (checked against Klipper's planner:
            # tests/test_gcode_iron_klippy.py)
            t = motion.dwell_s + motion.print_plain_s * self._calibration(self.layer) + motion.stop_go_s
            rec = {"layer": idx, "segments": len(ironing), "time_s": t, "sealed": 0}
            if self.model is not None:
                rec["sealed"] = self.model.iron(idx, np.asarray(ironing, float), len(self.corrections))
            self.corrections.append(rec)
        if t > timeout:
            self.clock_s += timeout
            raise PrinterError(f"simulated move took {t:.1f} s, over the {timeout:g} s timeout")
        self.clock_s += t
        await asyncio.sleep(0)
        del start_pos

    async def state(self) -> PrinterState:
        return PrinterState(position=tuple(self.m.pos), state=self.status, held_by_us=self.status == "held")

    async def bed_limits(self) -> BedLimits:
        return self.bed

    async def excluded_objects(self) -> set[str]:
        return set()

    async def keepalive(self) -> None:
        self.keepalives += 1

    async def notify(self, message: str) -> None:
        self.notices.append(message)

    async def hand_to_user(self, reason: str) -> None:
        self.handed_over.append(reason)
        self.status = "paused"

    # ---- internals -----------------------------------------------------
    def _check(self, old, new, extruding: bool) -> None:
        b = self.bed
        if not (b.xmin - 1e-6 <= new[0] <= b.xmax + 1e-6 and b.ymin - 1e-6 <= new[1] <= b.ymax + 1e-6 and new[2] <= b.zmax + 1e-6):
            self.violations.append(f"move outside the bed to {new}")
        if self.layer is not None and new[2] < self.layer.z - 1e-3:
            self.violations.append(f"Z {new[2]:.3f} below the layer at {self.layer.z:.3f}")
        if self.layer is not None and not extruding and new[2] < old[2] - 1e-6 and (new[0], new[1]) != (old[0], old[1]):
            self.violations.append(f"diagonal move down from {old} to {new}")

    def _check_restored(self, st) -> None:
        m = self.m
        where = tuple(v for v in (st.x, st.y, st.z))
        if None not in where and max(abs(a - b) for a, b in zip(m.pos, where)) > 1e-3:
            self.violations.append(f"after layer {self.layer.index}: nozzle left at {m.pos}, the file is at {list(where)}")
        if (m.abs_xyz, m.abs_e) != (st.absolute_xyz, st.absolute_e):
            self.violations.append(f"after layer {self.layer.index}: modes G9{0 if m.abs_xyz else 1}/M8{2 if m.abs_e else 3} "
                                   f"changed from the file's G9{0 if st.absolute_xyz else 1}/M8{2 if st.absolute_e else 3}")
        if st.f and abs(m.f - st.f) > 1e-6:
            self.violations.append(f"after layer {self.layer.index}: feedrate F{m.f:g} instead of the file's F{st.f:g}")
        if st.absolute_e and abs(m.e - st.e) > 1e-4:
            self.violations.append(f"after layer {self.layer.index}: E at {m.e:.5f} instead of {st.e:.5f}")

    def _calibration(self, layer: Layer) -> float:
        """Estimated / plain (length / F) time of the layer's own moves: scales the plain time
        of its ironing to the layer's estimate (accelerations, junctions)."""
        if layer.index not in self._plain_cache:
            st = cached_moves(self.pf, layer)
            d = np.sqrt((st.x1 - st.x0) ** 2 + (st.y1 - st.y0) ** 2 + (st.z1 - st.z0) ** 2)
            v = np.minimum(np.maximum(np.asarray(st.f, float), 1.0) / 60.0, self.m.max_speed)
            plain = float(np.sum(d / v))
            self._plain_cache[layer.index] = (layer.time_s / plain) if plain > 0 and layer.time_s > 0 else 1.0
        return self._plain_cache[layer.index]


# ------------------------------------------------------------------ camera
def sim_camera_model(pf: PrintFile, px_per_mm: float = SIM_PX_PER_MM, margin_mm: float = 4.0,
                     layers: Iterable[Layer] | None = None) -> CameraModel:
    """A head camera like the paper's (looking down from 56 mm, 40 mm behind the nozzle) at
    `px_per_mm` on the layer, with its sensor cropped to the part: only the pixels that can
    see the part (a region of interest), so each frame renders quickly."""
    boxes = []
    for lay in layers or pf.layers:
        for lp in lay.loops:
            if len(lp.points):
                p = lp.points
                boxes.append((p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()))
    if boxes:
        w_mm = max(b[2] for b in boxes) - min(b[0] for b in boxes)
        h_mm = max(b[3] for b in boxes) - min(b[1] for b in boxes)
    else:
        w_mm = h_mm = 20.0
    w = int(math.ceil((w_mm + 2 * margin_mm) * px_per_mm / 16) * 16)
    h = int(math.ceil((h_mm + 2 * margin_mm) * px_per_mm / 16) * 16)
    f = px_per_mm * 56.0            # 56 mm from the camera to a layer 1 mm below the nozzle
    K = np.array([[f, 0, w / 2.0], [0, f, h / 2.0], [0, 0, 1]])
    return CameraModel((w, h), K, np.zeros(5), look_down_T_CN((0.0, -40.0, 55.0)), source="simulated head camera")


class SimCamera:
    """The Camera port: a render of the current layer from where the printer is."""

    def __init__(self, printer: SimPrinter, calibration: CameraModel, faults: dict[int, str] | None = None,
                 seed: int = 0, latency_s: float = CAPTURE_LATENCY_S, offset_mm: tuple[float, float] = (0.0, 0.0)):
        self.printer = printer
        self.offset_mm = (float(offset_mm[0]), float(offset_mm[1]))   # the mount off its calibration (a slipped camera)
        self.cal = calibration
        self.faults = dict(faults or {})
        self.seed = seed
        self.latency_s = latency_s
        self.captures = 0

    async def capture(self, after: float, timeout: float):
        lay = self.printer.layer
        fault = self.faults.get(lay.index if lay else 0)
        self.captures += 1
        if fault == "timeout":
            await asyncio.sleep(timeout + 60.0)     # the controller's own timeout must cut this
            raise CameraError("no frame (simulated timeout)")
        if fault == "error":
            raise CameraError("simulated camera error (fault injection)")
        self.printer.clock_s += self.latency_s
        if fault == "none":
            return None
        w, h = self.cal.image_size
        if fault == "black":
            return np.zeros((h, w, 3), np.uint8)
        if fault == "small":
            return np.full((h // 2, w // 2, 3), 128, np.uint8)
        defects = self.printer.model.open_defects(lay.index) if self.printer.model else []
        pos = tuple(self.printer.m.pos)
        pos = (pos[0] + self.offset_mm[0], pos[1] + self.offset_mm[1], pos[2])
        pf = self.printer.pf
        strokes = layer_strokes(pf, lay)
        below = strokes_below(pf, lay)
        img = await asyncio.to_thread(render_frame, strokes, below, lay, defects, self.cal, pos,
                                      self.seed * 100003 + 7919 * lay.index + self.captures, pf)
        return img


_MOVES_CACHE: dict = {}


def cached_moves(pf: PrintFile, layer: Layer):
    """The G-code core's moves of a layer (a small cache: the model, printer and camera share it)."""
    from ..gcode.moves import layer_moves

    key = (id(pf), layer.index)
    hit = _MOVES_CACHE.get(key)
    if hit is None or hit[0] is not pf:
        if len(_MOVES_CACHE) > 24:
            _MOVES_CACHE.pop(next(iter(_MOVES_CACHE)))
        hit = (pf, layer_moves(pf, layer))
        _MOVES_CACHE[key] = hit
    return hit[1]


def layer_strokes(pf: PrintFile, layer: Layer):
    """The layer's moves as the renderer's Strokes."""
    from ..vision.render import Strokes

    return Strokes.of(cached_moves(pf, layer))


BELOW_LAYERS = 10  # through sparse infill (PrusaSlicer combines it every few thin layers) the camera sees several layers down


def strokes_below(pf: PrintFile, layer: Layer, n: int = BELOW_LAYERS):
    """The extrusion of the `n` layers under `layer`, as one Strokes (None on the first layer)."""
    from ..vision.render import Strokes

    parts = [layer_strokes(pf, pf.layer(i)).extruding() for i in range(max(1, layer.index - n), layer.index)]
    parts = [p for p in parts if len(p)]
    if not parts:
        return None
    return Strokes(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("x0", "y0", "x1", "y1", "e")))


def render_frame(strokes, below, layer: Layer, defects: list[Defect], cal: CameraModel, pose, seed: int,
                 pf: PrintFile) -> np.ndarray:
    """The layer as the camera sees it, by the vision core's renderer."""
    from ..vision.render import DefectSpec, render_layer

    specs = [DefectSpec(d.x, d.y, d.size if d.kind == "hole" else d.length, d.kind,
                        None if d.kind == "hole" else math.degrees(d.angle)) for d in defects]
    img, _truth = render_layer(cal, pose, layer.z, strokes, height=layer.height, below=below,
                               filament_diameter=pf.filament_diameter, nozzle_mm=pf.nozzle_diameter,
                               defects=specs, seed=seed, full_frame=False)
    return img


# ------------------------------------------------------------------ the run
async def run_simulation(pf: PrintFile, preset_name: str = "medium", seed: int = 0, mode: str = "closed",
                         policy: Policy | None = None, report_dir: str | None = None,
                         calibration: CameraModel | None = None, layers: Iterable[int] | None = None,
                         camera_faults: dict[int, str] | None = None, printer_faults: dict[int, str] | None = None,
                         on_layer: Callable[[int, object], None] | None = None,
                         disable_at: int | None = None, source_name: str | None = None,
                         truth_extra: dict | None = None, wipe=None,
                         camera_offset_mm: tuple[float, float] = (0.0, 0.0)) -> dict:
    """Print `pf` on the simulator: mode "open" (no inspection), "closed" or "shadow".

    `wipe`: None (no wipe tower: the demo's figures), "capture" (the wipe placed so the
    capture pose is its stroke's start, gcode.wipe.plan_wipe with the camera), "beside" (the
    placement without the camera: beside the part), or a WipePlan. Its strokes run after each
    inspected layer and their time counts in the time added.

    Returns the figures (see `clp simulate --json`) plus "records" (LayerRecords, closed/shadow),
    "printer", "camera", "model" and "controller" objects for tests. report.json gets the
    simulation's truth (`simulation`: defects made, defects left in the part), with
    `truth_extra` added (e.g. the open-loop run's defects left in the part)."""
    from ..control.controller import Controller
    from ..errors import ClpError

    if mode not in ("open", "closed", "shadow"):
        raise ClpError(f"mode must be open, closed or shadow, got {mode!r}")
    pre = preset(preset_name)
    model = DefectModel(pf, pre, seed)
    printer = SimPrinter(pf, model, faults=printer_faults)
    todo = [pf.layer(i) for i in layers] if layers is not None else list(pf.layers)
    pol = policy or Policy()
    if mode == "shadow" and not pol.shadow:
        pol = Policy.from_dict({"shadow": True}, base=pol)
    ctl = None
    camera = None
    if mode != "open":
        cal = calibration or sim_camera_model(pf, layers=todo)
        camera = SimCamera(printer, cal, faults=camera_faults, seed=seed, offset_mm=camera_offset_mm)
        if isinstance(wipe, str):
            from ..gcode.wipe import plan_wipe

            if wipe not in ("capture", "beside"):
                raise ClpError(f"wipe must be capture or beside, got {wipe!r}")
            wipe = plan_wipe(pf, bed=printer.bed.as_bbox(), camera=cal if wipe == "capture" else None, lift=pol.lift_mm)
        ctl = Controller(pf, printer, camera, cal, pol, report_dir=report_dir, source_name=source_name,
                         settings_extra={"preset": pre.name, "seed": seed, "mode": mode, "simulated": True})
    open_time = 0.0
    handed_at = None
    t_wall = time.perf_counter()
    for n, layer in enumerate(todo):
        if printer.status == "paused":
            handed_at = handed_at or layer.index
            break                     # handed to the user: nothing resumes by itself
        if disable_at is not None and ctl is not None and layer.index == disable_at:
            ctl.set_enabled(False)
        printer.print_layer(layer)
        open_time += layer.time_s
        rec = None
        if ctl is not None:
            extra = {"wipe_start": wipe.start_xy(layer.index)} if wipe is not None and wipe.at_capture else {}
            rec = await ctl.handle_layer(LayerContext(layer.index, layer.z, layer.bbox, extra=extra))
            if not rec.release:
                handed_at = layer.index
            elif wipe is not None and printer.status == "printing":
                from ..gcode.wipe import wipe_stroke_gcode

                nxt = todo[n + 1] if n + 1 < len(todo) else None
                printer.run_wipe(wipe_stroke_gcode(wipe, layer.index, layer.z, layer.height, layer.end_state),
                                 layer, nxt, wipe.travel_f)
        if on_layer:
            on_layer(n + 1, rec)
    if ctl is not None and ctl.writer is not None:
        # What only a simulation knows, kept apart from what the camera saw (the report names both).
        ctl.writer.data["simulation"] = {"defects_injected": model.injected, "defects_left_in_part": model.remaining,
                                         **(truth_extra or {})}
    summary = await ctl.finish() if ctl is not None else None
    s = ctl.summary() if ctl is not None else {}
    recs = ctl.record if ctl is not None else []
    wipe_s = sum(w["travel_s"] + w["stroke_s"] + w["next_travel_s"] for w in printer.wipes)
    added = sum(r.added_time_s for r in recs) + wipe_s
    detected = sum(r.defects_before or 0 for r in recs if r.judged)
    result = {
        "file": source_name or (pf.path and str(pf.path)),
        "preset": pre.name,
        "seed": seed,
        "mode": mode,
        "layers": len(todo),
        "layers_printed": sum(1 for _ in recs) if ctl is not None else len(todo),
        "inspected": s.get("inspected", 0),
        "not_judged": s.get("not_judged", 0),
        "corrected_layers": s.get("corrected_layers", 0),
        "corrected_layers_pct": round(100.0 * s.get("corrected_layers", 0) / len(todo), 2) if todo else 0.0,
        "passes": s.get("passes", 0),
        "over_threshold_layers": s.get("over_threshold_layers", 0),
        "defects_injected": model.injected,
        "defects_detected": detected,
        "defects_remaining": model.remaining,
        "defects_remaining_detected": s.get("defects_remaining", 0),
        "corrections_sent": len(printer.corrections),
        "height_added_mm": round(model.bulge_mm, 4),
        "time_open_loop_s": round(open_time, 2),
        "time_closed_loop_s": round(open_time + added, 2),
        "time_overhead_pct": round(100.0 * added / open_time, 2) if open_time > 0 else 0.0,
        "inspection_s_per_layer": s.get("inspection_s_per_layer"),
        "controller_ms_per_layer": s.get("controller_ms_per_layer"),
        "handed_to_user_at_layer": handed_at,
        "wipe": _wipe_figures(wipe, printer.wipes, recs) if wipe is not None else None,
        "violations": len(printer.violations),
        "wall_s": round(time.perf_counter() - t_wall, 2),
        "report_dir": report_dir if ctl is not None else None,
    }
    result["_objects"] = {"records": recs, "printer": printer, "camera": camera, "model": model, "controller": ctl,
                          "report": summary}
    return result


def _wipe_figures(plan, wipes: list[dict], recs) -> dict:
    """Per layer (means over the layers that had a wipe): the wipe's travel and stroke, the next
    layer's travel from the stroke's end (difference to the file's own), and the whole time the
    layer adds: inspection, the controller's travel to the wipe's start, the wipe, the next travel."""
    n = max(1, len(wipes))
    by = {w["layer"]: w for w in wipes}
    added = [r.added_time_s + by[r.index]["travel_s"] + by[r.index]["stroke_s"] + by[r.index]["next_travel_s"]
             for r in recs if r.index in by]
    return {"placement": plan.placement(), "at_capture": plan.at_capture, "strokes": len(wipes),
            "captured_at_wipe_layers": sum(1 for r in recs if r.at_wipe),
            "travel_s_per_layer": round(sum(w["travel_s"] for w in wipes) / n, 4),
            "stroke_s_per_layer": round(sum(w["stroke_s"] for w in wipes) / n, 4),
            "next_travel_s_per_layer": round(sum(w["next_travel_s"] for w in wipes) / n, 4),
            "added_s_per_layer": round(sum(added) / len(added), 4) if added else None}


def simulate(pf: PrintFile, **kw) -> dict:
    return asyncio.run(run_simulation(pf, **kw))


def public(result: dict) -> dict:
    """The result without the objects (what --json prints)."""
    return {k: v for k, v in result.items() if not k.startswith("_")}
