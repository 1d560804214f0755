"""The one controller: the paper's Algorithm 1 per layer, against two ports.

Public API (other hosts call these; keep the names):

    ctl = Controller(pf, printer, camera, calibration, policy, report_dir=None, source_name=None,
                     settings_extra=None)   # settings_extra: more keys for the report's "settings"
    rec = await ctl.handle_layer(LayerContext(index, z, bbox, hold_id, extra))   -> LayerRecord
    ctl.set_enabled(False)          # takes effect from the next layer
    ctl.stop_layer(reason, discard=False)  # the layer being handled ends at its next safe point
    summary = await ctl.finish()    # writes report.json (+ report.html when available)
    ctl.report()                    # the report dict so far; ctl.record: list[LayerRecord]

`pf` is the indexed file (gcode.model.PrintFile); `printer` / `camera` implement
control.ports.Printer / Camera; `calibration` is a vision.camera.CameraModel;
`policy` a control.policy.Policy.

Per layer: move to the capture pose (unless the host is there already:
`ctx.extra["at_pose"]`; a layer larger than one frame: each view of the vision
core's capture plan, detections merged; when the host says where the layer's wipe
stroke starts, `ctx.extra["wipe_start"] = (x, y)`, and the camera sees the layer from
there, that is the pose: the nozzle waits over the wipe tower and stays there at the
end, the wipe starting from it, instead of going back to the layer end) -> settle (G4, unless `ctx.extra["settled"]`) -> capture
-> detect (in a worker thread) -> decide (count >= threshold) -> correct
(whole-layer ironing, or local ironing around located defects) -> re-inspect
-> ... up to max_passes -> escalate when defects remain -> back to where the
print was -> return. Every step has a timeout and `printer.keepalive()` runs
between steps. A failure at any step is recorded on the layer (judged=False or
an `error`) and the layer is released: handle_layer never raises (except
cancellation) and never leaves the print waiting. `LayerRecord.release` is
False only when escalation `pause` handed the print to the user
(printer.hand_to_user): then the host must not resume by itself.

Durations: move / settle / capture / correct are on the printer's clock
(`printer.clock()` when the host has one, e.g. the simulator's simulated time,
else time.monotonic()); detect is host compute time.
"""
from __future__ import annotations

import asyncio
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..errors import CameraError, ClpError, PrinterError
from ..gcode.model import Layer, PrintFile
from ..vision.camera import CameraModel
from .policy import Policy
from .ports import BedLimits, Camera, LayerContext, Printer
from .report import ReportWriter
from . import correction, steps

log = logging.getLogger(__name__)


@dataclass
class LayerRecord:
    index: int
    z: float
    judged: bool = False            # a defect count was obtained (first inspection)
    defects_before: int | None = None
    passes: int = 0                 # correction passes run
    defects_after: int | None = None  # count at the last inspection (== before when not corrected)
    corrected: bool = False
    escalated: bool = False
    escalation: str | None = None   # what escalation did: notify | pause | continue
    would_correct: bool = False     # over threshold (in shadow mode: what would have been corrected)
    skipped: str | None = None      # "disabled" | "below start_layer" | "no loops" (not inspected)
    error: str | None = None        # the failure that stopped this layer's loop, if any
    frames: list[str] = field(default_factory=list)
    durations_s: dict[str, float] = field(default_factory=lambda: {k: 0.0 for k in ("move", "settle", "capture", "detect", "correct")})
    added_time_s: float = 0.0
    controller_ms: float = 0.0      # the controller's own time (excluding awaits on printer, camera, detection)
    inspections: list[dict] = field(default_factory=list)  # per inspection: {"pass": p, "count": n, "tally": t, "defects": [{x_mm, y_mm, area_mm2[, kind gap|underextrusion, length_mm, width_mm, weight]}], "registration", "holes", "gaps", "underextrusion"}
    captures: list[dict] = field(default_factory=list)     # per saved frame: {"frame", "pass", "pose", "roi"} (roi: crop box in the full frame, px)
    release: bool = True            # False: handed to the user (escalation pause); never resume automatically
    pose: list[float] | None = None
    chamber_frame: str | None = None  # the chamber (overview) camera's frame of this layer, when one is configured
    at_wipe: bool = False           # captured from the wipe's start and left there for the wipe (no way back)
    corrections: list[dict] = field(default_factory=list)  # per pass: {"pass", "mode", "why", "registration_mm", "allowed_mm", "share", "patches", "hops", "travels", "tour_mm", "reinspect"}
    defects_after_predicted: bool = False  # defects_after is the seal rule's prediction (re-inspection skipped)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["durations_s"] = {k: round(v, 4) for k, v in self.durations_s.items()}
        d["added_time_s"] = round(self.added_time_s, 3)
        d["controller_ms"] = round(self.controller_ms, 3)
        return d


def steps_vision_extras(det) -> dict:
    """What the vision core adds to an inspection beyond the count: the outline registration's
    correction, the round holes and the thin gaps along the lines (length, width, weight)."""
    out: dict[str, Any] = {}
    reg = getattr(det, "registration", None)
    if reg:
        out["registration"] = dict(reg)
    holes = getattr(det, "holes", None)
    if holes is not None:
        out["holes"] = int(holes)
    gaps = getattr(det, "gaps", None) or []
    if gaps:
        out["gaps"] = [g.to_dict() if hasattr(g, "to_dict") else dict(g) for g in gaps]
    look = getattr(det, "normal_look", None)
    if look:
        out["normal_look"] = dict(look)
    under = getattr(det, "underextrusion", None)
    if under is not None:      # measured (with the layer's lines), flagged or not
        out["underextrusion"] = under.to_dict() if hasattr(under, "to_dict") else dict(under)
    return out


def registration_summary(recs) -> dict | None:
    """Per-print view of the outline registration: the corrections of the first inspection of
    each layer, their largest shift, and the drift (how far the correction wandered from the
    first layer's: a slipping camera mount shows here)."""
    rows = []
    for r in recs:
        reg = (r.inspections[0] if r.inspections else {}).get("registration")
        if reg:
            rows.append((r.index, reg))
    if not rows:
        return None
    ok = [(i, g) for i, g in rows if g.get("ok")]
    out: dict[str, Any] = {"layers": len(rows), "poor_fits": len(rows) - len(ok)}
    if ok:
        xy = np.array([[g.get("dx_mm", 0.0), g.get("dy_mm", 0.0)] for _, g in ok], float)
        d = np.hypot(*(xy - xy[0]).T)
        out.update(max_shift_mm=round(float(np.hypot(*xy.T).max()), 3), drift_mm=round(float(d.max()), 3),
                   drift_layer=int(ok[int(np.argmax(d))][0]), last_shift_mm=[round(float(v), 3) for v in xy[-1]],
                   max_turn_deg=round(float(max(abs(g.get("deg", 0.0)) for _, g in ok)), 3))
    return out


class _StepFailed(Exception):
    """A step failed; the message is what the report says."""


class Controller:
    def __init__(self, pf: PrintFile, printer: Printer, camera: Camera, calibration: CameraModel,
                 policy: Policy | None = None, report_dir: str | None = None, source_name: str | None = None,
                 settings_extra: dict | None = None, chamber_camera: Camera | None = None):
        self.pf = pf
        self.printer = printer
        self.camera = camera
        self.chamber_camera = chamber_camera  # overview only: never judged, a failure never touches the layer
        self.calibration = calibration
        self.policy = policy or Policy()
        self._enabled = self.policy.enabled
        self._next_enabled = self._enabled
        self.record: list[LayerRecord] = []
        self.abandoned: set[int] = set()    # layers a host gave up on (its worker hung): their late end is not recorded
        try:
            self._settings = self._base_settings = self.policy.detect_settings()
        except (TypeError, ValueError) as exc:
            raise ClpError(f"policy: bad detect settings: {exc}") from None
        from ..vision.look import NormalLook

        self._look = NormalLook()   # the print's normal look, learned from its clean layers
        self._coverage_key, self._coverage = None, None
        self._bed: BedLimits | None = None
        self._clock = getattr(printer, "clock", None) or time.monotonic
        name = source_name or (pf.path and str(pf.path).rsplit("/", 1)[-1])
        settings = self.policy.to_dict()
        settings.update(settings_extra or {})
        extra = {"gcode": str(pf.path) if pf.path else None, "outline": steps.outline_of(pf)}
        try:
            if report_dir:
                os.makedirs(report_dir, exist_ok=True)
                calibration.save(os.path.join(report_dir, "camera.yaml"))
                settings["calibration"] = "camera.yaml"
            self.writer = ReportWriter(report_dir, name, settings, jpeg_quality=self.policy.jpeg_quality, extra=extra)
        except OSError as exc:
            raise ClpError(f"report folder {report_dir}: cannot write there ({exc.strerror or exc}): give another --report DIR") from None
        self._handed_over = False
        self._stop: tuple[str, bool] | None = None
        # the latest inspection's frames and findings, for a host that shows the layer (its webcam image)
        self.last_view: dict | None = None
        # the last layer's software steps, seconds (planning, saving frames, writing the report):
        # where a host's hold time goes beyond the printer and the camera (not in the report)
        self.split: dict[str, float] = {}
        # a host that saves the frames after the layer's answer (the image worker) sets this:
        # the names go into the record at once, the JPEGs are written by write_frames()
        self.defer_frames = False
        self.pending_frames: list[tuple[int, str, Any, Any]] = []

    # ---- public -------------------------------------------------------
    def set_enabled(self, on: bool) -> None:
        """Enable or disable the loop; a layer already being handled finishes as it started."""
        self._next_enabled = bool(on)

    def stop_layer(self, reason: str, discard: bool = False) -> None:
        """The host's word that the layer being handled (between layers: the next one) ends at
        its next safe point: no further capture or correction pass starts, the step running now
        finishes and the nozzle still goes back. `discard`: its inspection does not count (the
        layer is recorded as skipped, "discarded: <reason>"). Cleared when that layer ends."""
        self._stop = (str(reason), bool(discard) or bool(self._stop and self._stop[1]))

    def _check_stop(self) -> None:
        if self._stop is not None:
            raise _StepFailed(f"stopped at a safe point: {self._stop[0]}")

    @property
    def enabled(self) -> bool:
        return self._next_enabled

    def report(self) -> dict:
        d = dict(self.writer.data)
        d["summary"] = self.summary()
        return d

    async def finish(self) -> dict:
        """The report with its summary, written (report.json, report.html) off the event loop;
        a write that fails is noted in the returned report, never raised at the end of a print."""
        try:
            return await asyncio.to_thread(self.writer.finish, self.summary())
        except OSError as exc:
            rep = self.report()
            rep["write_error"] = f"report not written: {exc}"
            return rep

    def summary(self) -> dict:
        recs = self.record
        added = sum(r.added_time_s for r in recs)
        base = float(self.pf.total_time_s or sum(l.time_s for l in self.pf.layers) or 0.0)
        judged = [r for r in recs if r.judged]
        return {
            "layers": len(recs),
            "inspected": len(judged),
            "not_judged": sum(1 for r in recs if not r.judged and not r.skipped),
            "corrected_layers": sum(1 for r in recs if r.corrected),
            "passes": sum(r.passes for r in recs),
            "over_threshold_layers": sum(1 for r in recs if r.would_correct),
            "escalated_layers": sum(1 for r in recs if r.escalated),
            "defects_detected": sum(r.defects_before or 0 for r in judged),
            "defects_remaining": sum(r.defects_after or 0 for r in judged),
            "added_time_s": round(added, 2),
            "print_time_s": round(base, 2),
            "time_overhead_pct": round(100.0 * added / base, 2) if base > 0 else None,
            "inspection_s_per_layer": round(sum(_inspection_s(r) for r in judged) / len(judged), 4) if judged else None,
            "controller_ms_per_layer": round(sum(r.controller_ms for r in recs) / len(recs), 4) if recs else None,
            "handed_to_user": self._handed_over,
            "registration": registration_summary(recs),
            "normal_look": self._look.to_dict(),
            "gaps_detected": sum(len((r.inspections[0] if r.inspections else {}).get("gaps", [])) for r in judged),
        }

    async def handle_layer(self, ctx: LayerContext) -> LayerRecord:
        self._enabled = self._next_enabled
        rec = LayerRecord(index=ctx.index, z=float(ctx.z))
        t_start = time.perf_counter()
        self._awaited = 0.0
        self.split = {}
        try:
            await self._run_layer(ctx, rec)
        except asyncio.CancelledError:
            raise
        except _StepFailed as exc:
            rec.error = rec.error or str(exc)
        except Exception as exc:  # the print must go on, whatever broke
            rec.error = rec.error or f"{type(exc).__name__}: {exc}"
        stop, self._stop = self._stop, None
        if stop is not None and stop[1]:
            rec.judged, rec.skipped = False, f"discarded: {stop[0]}"
            if rec.error and rec.error.startswith("stopped at a safe point"):
                rec.error = None
        rec.controller_ms = max(0.0, (time.perf_counter() - t_start - self._awaited) * 1000.0)
        rec.added_time_s = sum(rec.durations_s.values())
        if ctx.index in self.abandoned:
            return rec          # the host has recorded this layer already (not judged, with why)
        if self.chamber_camera is not None and rec.judged:
            await self._chamber_frame(rec)
        self.record.append(rec)
        t = time.perf_counter()
        try:  # the report's JSON write (fsync) stays off the event loop
            if self.writer.due():
                await asyncio.to_thread(self.writer.add_layer, rec.to_dict())
            else:                       # in memory only (a host writes it later): no thread hop
                self.writer.add_layer(rec.to_dict())
        except OSError as exc:
            rec.error = rec.error or f"report not written: {exc}"
        self._spent("report", t)
        return rec

    def _spent(self, key: str, since: float) -> None:
        self.split[key] = self.split.get(key, 0.0) + time.perf_counter() - since

    # ---- the loop -----------------------------------------------------
    async def _run_layer(self, ctx: LayerContext, rec: LayerRecord) -> None:
        pol = self.policy
        if not self._enabled:
            rec.skipped = "disabled"
            return
        if self._stop is not None:
            rec.skipped = f"stopped: {self._stop[0]}"
            return
        if ctx.index < pol.start_layer:
            rec.skipped = "below start_layer"
            return
        layer = self.layer_for(ctx)
        if layer is None:
            rec.error = f"layer {ctx.index} (z {ctx.z}) is not in the file"
            return
        loops = [lp for lp in layer.loops if len(lp.points) >= 3]
        if not loops:
            rec.skipped = "no loops"
            return
        if self._bed is None:
            self._bed = await self._await(self.printer.bed_limits(), pol.move_timeout_s, "bed limits")
        start = await self._await(self.printer.state(), pol.move_timeout_s, "printer state")
        t = time.perf_counter()
        plan, poses = steps.capture_views(layer, self.calibration, self._bed, pol.lift_mm, start.position)
        anchor = steps.wipe_start_pose(ctx.extra.get("wipe_start"), layer, self.calibration, self._bed, pol.lift_mm)
        self._spent("plan", t)
        if anchor is not None:
            plan, poses = None, [anchor]
            rec.at_wipe = True
        self._at_anchor = False
        pose = poses[0]
        rec.pose = [round(v, 3) for v in pose]
        views = (plan, poses)
        excluded = await self._await(self.printer.excluded_objects(), pol.move_timeout_s, "excluded objects")
        self._excluded = set(excluded or ())
        moved = not ctx.extra.get("at_pose")
        returned = False
        try:
            count, dets, frame = await self._inspect(ctx, rec, layer, loops, views, 0, start.position)
            rec.judged = True
            rec.defects_before = rec.defects_after = count
            rec.would_correct = count >= pol.threshold
            self._learn(rec, dets[1], count)
            await self._save_frames(rec, frame, dets, 0, flagged=rec.would_correct)
            if not rec.would_correct or pol.shadow:
                return
            while count >= pol.threshold and rec.passes < pol.max_passes:
                await self._keepalive()
                self._check_stop()
                moved = True   # from here on the nozzle is wherever the ironing left it
                self._at_anchor = False
                await self._correct(rec, layer, dets, self._excluded, pose)
                rec.passes += 1
                rec.corrected = True
                await self._keepalive()
                skip = correction.skip_reinspect(pol, rec.corrections[-1], dets[0], self.pf.line_width)
                if skip:
                    rec.corrections[-1]["reinspect"] = f"skipped: {skip}"
                    rec.defects_after, rec.defects_after_predicted = 0, True
                    return
                rec.corrections[-1]["reinspect"] = "done"
                try:
                    here = await self._await(self.printer.state(), pol.move_timeout_s, "printer state")
                    count, dets, frame = await self._inspect(ctx, rec, layer, loops, views, rec.passes, here.position)
                except _StepFailed as exc:
                    rec.error = f"re-inspection after pass {rec.passes}: {exc}"
                    rec.defects_after = None
                    return
                rec.defects_after = count
                await self._save_frames(rec, frame, dets, rec.passes, flagged=count >= pol.threshold)
            if count >= pol.threshold:
                if pol.escalation == "pause" and moved:
                    # back where the print was first: the user's PAUSE parks from there and RESUME returns there
                    returned = True
                    rec.at_wipe = False
                    await self._return_to(start.position, pose, layer, rec)
                await self._escalate(rec, count)
        except _StepFailed as exc:
            rec.error = str(exc)
        finally:
            if rec.at_wipe and not returned and self._at_anchor:
                # the wipe starts here: no way back to the layer end (the next layer's travel
                # starts from the wipe's end); only the file's modes and feedrate come back
                await self._send_quiet(steps.stay_gcode(layer), rec)
            elif rec.at_wipe and not returned and moved and not rec.error:
                # a pass left the nozzle over the part (its re-inspection skipped): over to the
                # wipe's start at the capture height, where the wipe goes on
                await self._return_to(tuple(pose[:3]), pose, layer, rec)
            elif moved and not returned:
                rec.at_wipe = False
                await self._return_to(start.position, pose, layer, rec)

    def layer_for(self, ctx: LayerContext) -> Layer | None:
        layers = self.pf.layers
        if 1 <= ctx.index <= len(layers) and abs(layers[ctx.index - 1].z - ctx.z) < 0.02 + 1e-9:
            return layers[ctx.index - 1]
        # the host's numbering may differ (prepared file, rafts): fall back to the layer at that Z
        best = min(layers, key=lambda l: abs(l.z - ctx.z), default=None)
        if best is not None and abs(best.z - ctx.z) < 0.02 + 1e-9:
            return best
        if 1 <= ctx.index <= len(layers) and ctx.z <= 0:
            return layers[ctx.index - 1]
        return None

    async def _inspect(self, ctx, rec, layer, loops, views, pass_no, from_pos):
        """One inspection: a frame per view (one view unless the layer is larger than the frame),
        detections merged so each defect counts once. Returns (count, (defects, detection,
        per-view detections), per-view frames)."""
        plan, poses = views
        frames, dets = [], []
        for k, pose in enumerate(poses):
            self._check_stop()
            first = pass_no == 0 and k == 0 and len(poses) == 1
            frame, det = await self._view(ctx, rec, layer, loops, pose, first, from_pos if k == 0 else None)
            frames.append((pose, frame))
            dets.append(det)
        det = dets[0] if len(dets) == 1 else steps.merge_views(plan, dets)
        try:
            count, defects = steps.defects_of(det)
        except ValueError as exc:
            raise _StepFailed(str(exc)) from None
        extras = steps_vision_extras(det)
        # Gaps along the lines are defects too (listed with their length and width); the
        # decision weighs each by its length (the tally), the count lists them one each.
        defects = defects + [{"x_mm": g["x_mm"], "y_mm": g["y_mm"], "area_mm2": round(g["length_mm"] * g["width_mm"], 4),
                              "kind": "gap", "length_mm": g["length_mm"], "width_mm": g["width_mm"], "weight": g["weight"],
                              "angle_deg": g.get("angle_deg")}
                             for g in extras.get("gaps", [])]
        under = getattr(det, "underextrusion", None)
        if under is not None and under.flagged:
            # the layer under-extruded along its lines: one layer-wide finding (vision/grooves.py)
            defects.append(under.as_defect())
        insp = {"pass": pass_no, "count": len(defects), "tally": count, "defects": defects}
        insp.update(extras)
        rec.inspections.append(insp)
        self.last_view = {"layer": rec.index, "pass": pass_no, "z": layer.z, "frames": frames, "defects": defects,
                          "loops": [lp.points for lp in loops]}
        return count, (defects, det, dets), frames

    def _learn(self, rec: LayerRecord, det, count: int) -> None:
        """A clean layer (none found; in shadow mode: under the threshold) teaches the normal look;
        once learned, the following layers are judged with it."""
        if not hasattr(self._base_settings, "mode"):
            return
        clean = count == 0 or (self.policy.shadow and count < self.policy.threshold)
        if self._look.update(det, rec.index, clean=clean):
            self._settings = self._look.settings(self._base_settings)

    def _detect(self, frame, loops, layer: Layer, pose):
        """Runs on a worker thread. The layer's own lines (coverage) are worked out once per layer."""
        cov = None
        if self.policy.coverage:
            key = (layer.index, frozenset(self._excluded))
            if self._coverage_key != key:
                self._coverage_key, self._coverage = key, steps.coverage_moves(self.pf, layer, self._excluded)
            cov = self._coverage
        return steps.run_detect(frame, loops, layer.z, self.calibration, pose, self._settings, self._excluded,
                                coverage=cov, layer_height=layer.height, filament_diameter=self.pf.filament_diameter)

    async def _view(self, ctx, rec, layer, loops, pose, first: bool, from_pos):
        pol = self.policy
        if not (first and ctx.extra.get("at_pose")):
            t = self._clock()
            await self._send(steps.move_gcode(pose, from_pos, pol.travel_speed_mm_s), pol.move_timeout_s, "move to the capture pose")
            # the way from the layer end to the wipe's start is the wipe's own travel (it went
            # there anyway): booked apart, still part of the time the layer adds
            key = "wipe_travel" if rec.at_wipe and first else "move"
            rec.durations_s[key] = rec.durations_s.get(key, 0.0) + self._clock() - t
            await self._keepalive()
        self._at_anchor = rec.at_wipe
        if pol.settle_s > 0 and not (first and ctx.extra.get("settled")):
            t = self._clock()
            await self._send(f"G4 P{int(round(pol.settle_s * 1000))}", pol.settle_s + pol.move_timeout_s, "settle")
            rec.durations_s["settle"] += self._clock() - t
        t = self._clock()
        after = time.monotonic()
        try:
            frame = await self._await(self.camera.capture(after, pol.capture_timeout_s), pol.capture_timeout_s + 0.5, "capture")
        finally:
            rec.durations_s["capture"] += self._clock() - t
        problem = steps.frame_problem(frame, self.calibration)
        if problem:
            raise _StepFailed(f"bad frame: {problem}")
        t = time.perf_counter()
        try:
            det = await self._await(asyncio.to_thread(self._detect, frame, loops, layer, pose), pol.detect_timeout_s, "detect")
        finally:
            rec.durations_s["detect"] += time.perf_counter() - t
        return frame, det

    async def _correct(self, rec, layer, dets, excluded, pose) -> None:
        pol = self.policy
        reg = (rec.inspections[-1] if rec.inspections else {}).get("registration")
        here = await self._await(self.printer.state(), pol.move_timeout_s, "printer state")
        start_xy = tuple(here.position[:3]) if here.position and None not in here.position[:2] else None
        # Every pass is followed by a move of ours from wherever it ends (to the capture pose, or
        # back to where the print was): a local pass ends lifted towards the pose, not at the layer's end.
        nxt = tuple(float(v) for v in pose[:3])
        # the rewrite reads the whole layer: off the event loop, like the image work
        t = time.perf_counter()
        gcode, info = await self._await(asyncio.to_thread(correction.plan_pass, self.pf, layer, pol, dets[0], reg, excluded,
                                                          self._bed, start_xy, nxt),
                                        pol.detect_timeout_s, "ironing G-code")
        self._spent("plan", t)
        rec.corrections.append({"pass": rec.passes + 1, **info})
        timeout = max(pol.correct_timeout_s, 3.0 * layer.time_s / max(pol.speed, 0.05))
        t = self._clock()
        try:
            await self._send(gcode, timeout, f"ironing pass {rec.passes + 1}")
        finally:
            rec.durations_s["correct"] += self._clock() - t

    async def _escalate(self, rec: LayerRecord, count: int) -> None:
        pol = self.policy
        rec.escalated = True
        rec.escalation = pol.escalation
        msg = f"clp: layer {rec.index} (z {rec.z:.2f}) still has {count} defects after {rec.passes} ironing pass(es)"
        if pol.escalation == "notify":
            await self._best_effort(self.printer.notify(msg))
        elif pol.escalation == "pause":
            try:
                await self._await(self.printer.hand_to_user(msg), pol.move_timeout_s, "hand to user")
                rec.release = False
                self._handed_over = True
            except _StepFailed as exc:
                rec.error = f"escalation pause failed ({exc}); the print goes on"
                await self._best_effort(self.printer.notify(msg + "; pausing failed, the print goes on"))

    async def _return_to(self, position, pose, layer: Layer, rec: LayerRecord) -> None:
        """Back to where the print was, in the file's modes (restores what our moves changed)."""
        t = self._clock()
        try:
            await self._send(steps.return_gcode(position, pose, layer, self.policy.travel_speed_mm_s), self.policy.move_timeout_s, "return")
        except _StepFailed as exc:
            rec.error = rec.error or str(exc)
        rec.durations_s["move"] += self._clock() - t

    async def _send_quiet(self, gcode: str, rec: LayerRecord) -> None:
        try:
            await self._send(gcode, self.policy.move_timeout_s, "restore modes")
        except _StepFailed as exc:
            rec.error = rec.error or str(exc)

    async def _chamber_frame(self, rec: LayerRecord) -> None:
        """One overview frame per inspected layer into the report (best effort, short timeout)."""
        if self.writer.dir is None or self.policy.frames == "none":
            return
        try:
            frame = await asyncio.wait_for(self.chamber_camera.capture(time.monotonic(), 3.0), 3.5)
            rec.chamber_frame = await asyncio.to_thread(self.writer.save_frame, rec.index, "chamber", frame)
        except (asyncio.TimeoutError, Exception) as exc:  # an overview must never cost the layer
            log.info("chamber camera: no frame for layer %d: %s", rec.index, exc)

    # ---- helpers ------------------------------------------------------
    async def _save_frames(self, rec: LayerRecord, frame, dets, pass_no: int, flagged: bool) -> None:
        """JPEG crops of the ROI, written in a worker thread; a failure only loses the frame."""
        if self.writer.dir is None or self.policy.frames == "none":
            return
        t = time.perf_counter()
        try:
            if self.defer_frames:           # names and crops only: the JPEGs come after the answer
                self._save_frames_now(rec, frame, dets, pass_no, flagged)
            else:
                await self._await(asyncio.to_thread(self._save_frames_now, rec, frame, dets, pass_no, flagged), 30.0,
                                  "save frames")
        except _StepFailed as exc:
            rec.error = rec.error or f"frame not saved: {exc}"
        self._spent("frames", t)

    def _save_frames_now(self, rec: LayerRecord, frames, dets, pass_no: int, flagged: bool) -> None:
        pol = self.policy
        if pol.frames == "flagged" and not rec.would_correct:
            return
        layer = self.pf.layer(rec.index) if 1 <= rec.index <= len(self.pf.layers) else None
        tiled = len(frames) > 1
        for k, ((pose, frame), det) in enumerate(zip(frames, dets[2])):
            tag = ("raw" if pass_no == 0 else f"p{pass_no}") + (f"_v{k + 1}" if tiled else "")
            roi = steps.roi_of(det, frame, self.calibration, layer, pose)
            if roi is not None:
                h, w = frame.shape[:2]
                roi = [max(0, int(roi[0])), max(0, int(roi[1])), min(w, int(math.ceil(roi[2]))), min(h, int(math.ceil(roi[3])))]
            shots = [(tag, roi)]
            if flagged and pass_no == 0 and roi is not None:
                shots.append(("full" + (f"_v{k + 1}" if tiled else ""), None))
            for name_tag, box in shots:
                if self.defer_frames and self.writer.dir is not None:
                    self.pending_frames.append((rec.index, name_tag, frame, box))
                    name = self.writer.frame_name(rec.index, name_tag)
                else:
                    name = self.writer.save_frame(rec.index, name_tag, frame, box)
                if name:
                    rec.frames.append(name)
                    rec.captures.append({"frame": name, "pass": pass_no, "pose": [round(v, 3) for v in pose], "roi": box})

    def take_frames(self) -> list:
        """The frames deferred so far, handed over (for write_frames)."""
        jobs, self.pending_frames = self.pending_frames, []
        return jobs

    def write_frames(self, jobs: list | None = None) -> list[str]:
        """The frames deferred so far (or `jobs` from take_frames), written (call off the
        event loop); the names that could not be written (each logged; its record still names it)."""
        if jobs is None:
            jobs = self.take_frames()
        failed = []
        for layer, tag, frame, box in jobs:
            try:
                ok = self.writer.save_frame(layer, tag, frame, box)
            except OSError as exc:
                log.warning("layer %d: frame %s not written: %s", layer, tag, exc)
                ok = None
            if not ok:
                failed.append(self.writer.frame_name(layer, tag))
        return failed

    async def _send(self, gcode: str, timeout: float, what: str) -> None:
        if not gcode:
            return
        await self._await(self.printer.send(gcode, timeout), timeout + 1.0, what)

    async def _keepalive(self) -> None:
        await self._best_effort(self.printer.keepalive())

    async def _best_effort(self, aw) -> None:
        try:
            await self._await(aw, self.policy.move_timeout_s, "printer")
        except _StepFailed:
            pass

    async def _await(self, aw, timeout: float, what: str):
        t = time.perf_counter()
        try:
            return await asyncio.wait_for(aw, timeout)
        except asyncio.TimeoutError:
            raise _StepFailed(f"{what}: timed out after {timeout:g} s") from None
        except (CameraError, PrinterError, ClpError) as exc:
            raise _StepFailed(f"{what}: {exc}") from None
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            raise _StepFailed(f"{what}: {type(exc).__name__}: {exc}") from None
        finally:
            self._awaited += time.perf_counter() - t


def _inspection_s(r: LayerRecord) -> float:
    """Time of one inspection (moves + settle + capture + detect), per inspection of the layer."""
    d = r.durations_s
    n = max(1, len(r.inspections))
    return (d["move"] + d["settle"] + d["capture"] + d["detect"]) / n
