"""Preflight at print start: does this printer have what this print's inspection needs?

Run once per print, before its first layer is held (the component waits for it):

* the layer hooks         CAPTURE_LAYER lines in the file (clp prepare);
* `[gcode_arcs]`          when the file uses G2/G3 (its ironing passes keep the arcs);
* `[respond]`             the macros and the component speak through RESPOND;
* `[firmware_retraction]` when the file uses G10/G11 (its ironing retracts the same way);
* `[clp_hold]`            the Klipper extra that holds each layer (install.sh links it);
* the wipe square (WIPE_Z lines) and the capture poses inside the bed limits;
* the calibration file present and sane (loaded, a plausible resolution on the layer);
* the camera answering (one frame of the calibration's size that is not black).

A failed check turns inspection off for this print (no layer is held: each is
recorded as not inspected, with why); it never stops the print.
`run_checks` is pure (data in, checks out); `probe_camera` is the one await.
"""
from __future__ import annotations

import re
import time
from dataclasses import asdict, dataclass
from typing import Any, Sequence

from ...control.ports import BedLimits

_WIPE = re.compile(rb"^WIPE_Z\b([^\n;]*)", re.M)
_PARAM = re.compile(rb"([A-Z_]+)=(-?[0-9.]+)")


@dataclass
class Check:
    name: str
    ok: bool
    message: str

    def to_dict(self) -> dict:
        return asdict(self)


def _has(settings: dict, section: str) -> bool:
    return any(k == section or k.startswith(section + " ") for k in settings)


def config_checks(settings: dict, uses_arcs: bool, uses_fw_retract: bool) -> list[Check]:
    """Klipper sections the print needs (`settings`: printer.configfile.settings)."""
    out = []
    need = [("respond", True, "the macros and the component report through RESPOND"),
            ("clp_hold", True, "the layer hold is the clp_hold Klipper extra (install.sh links it; [include clp.cfg] enables it)"),
            ("gcode_arcs", uses_arcs, "this file uses G2/G3 arcs and so do its ironing passes"),
            ("firmware_retraction", uses_fw_retract, "this file uses G10/G11 and so do its ironing passes")]
    for sec, needed, why in need:
        if not needed:
            continue
        ok = _has(settings, sec)
        out.append(Check(sec, ok, f"[{sec}] present" if ok else f"[{sec}] missing from printer.cfg: {why} - add [{sec}]"))
    return out


def hooks_check(pf) -> Check:
    """The file carries the layer hooks (CAPTURE_LAYER): else no layer is ever held."""
    ok = bool(getattr(pf, "prepared", False)) or _has_hooks(pf.data)
    return Check("hooks", ok, "CAPTURE_LAYER hooks present" if ok else
                 "the file has no CAPTURE_LAYER lines, so no layer is held: prepare it (clp prepare FILE, "
                 "or upload through Moonraker with [clp_klipper] prepare_on_upload)")


def _has_hooks(data) -> bool:
    return re.search(rb"^CAPTURE_LAYER\b", bytes(data), re.M) is not None


def wipe_squares(data: bytes | memoryview) -> list[dict[str, float]]:
    """The WIPE_Z parameters of a prepared file (one dict per line)."""
    out = []
    for m in _WIPE.finditer(bytes(data)):
        out.append({k.decode(): float(v) for k, v in _PARAM.findall(m.group(1))})
    return out


def wipe_placement(data: bytes | memoryview, squares: list[dict[str, float]] | None = None) -> str:
    """Where the wipe went and, when the capture pose is not its stroke's start, why (prepare's line)."""
    from ...gcode.prepare import placement_line

    line = placement_line(data)
    if line:
        return line
    return "wipe beside the part, capture elsewhere: prepared before the wipe said where it went"


def wipe_check(data: bytes | memoryview, bed: BedLimits) -> Check | None:
    sq = wipe_squares(data)
    if not sq:
        return None
    bad = []
    for p in sq:
        x, y, s = p.get("X", 0.0), p.get("Y", 0.0), p.get("SIZE", 0.0)
        ztop = p.get("Z", 0.0) + p.get("LIFT", 0.6)
        if x < bed.xmin or y < bed.ymin or x + s > bed.xmax or y + s > bed.ymax or ztop > bed.zmax:
            bad.append(p)
    if not bad:
        return Check("wipe_pose", True, f"wipe square inside the bed ({len(sq)} strokes; {wipe_placement(data, sq)})")
    p = bad[0]
    return Check("wipe_pose", False,
                 f"wipe square X={p.get('X'):g} Y={p.get('Y'):g} SIZE={p.get('SIZE', 0):g} (layer {int(p.get('LAYER', 0))}) "
                 f"leaves the bed X {bed.xmin:g}..{bed.xmax:g} Y {bed.ymin:g}..{bed.ymax:g}: prepare the file again for this printer")


def sample_layers(layers: Sequence[Any]) -> list[Any]:
    """The layers whose capture poses stand for the print: first, widest, last."""
    with_loops = [l for l in layers if any(len(lp.points) >= 3 for lp in l.loops)]
    if not with_loops:
        return []

    def width(l):
        xs = [float(v) for lp in l.loops for v in (lp.points[:, 0].min(), lp.points[:, 0].max())]
        ys = [float(v) for lp in l.loops for v in (lp.points[:, 1].min(), lp.points[:, 1].max())]
        return (max(xs) - min(xs)) * (max(ys) - min(ys))

    picks = [with_loops[0], max(with_loops, key=width), with_loops[-1]]
    seen, out = set(), []
    for l in picks:
        if id(l) not in seen:
            seen.add(id(l))
            out.append(l)
    return out


def pose_check(layers: Sequence[Any], cal, bed: BedLimits, lift: float) -> Check:
    """Each sampled layer's capture pose, computed without the bed's clamp, lies on the bed:
    a clamped pose would not centre the layer (part of it out of the frame)."""
    from ...control import steps
    for lay in sample_layers(layers):
        try:
            _, poses = steps.capture_views(lay, cal, None, lift)
        except Exception as exc:  # noqa: BLE001 - a bad calibration shows here too
            return Check("capture_pose", False, f"no capture pose for layer {lay.index}: {exc}")
        for x, y, z in poses:
            if not bed.contains(x, y) or z > bed.zmax:
                return Check("capture_pose", False,
                             f"capture pose X{x:.1f} Y{y:.1f} Z{z:.1f} for layer {lay.index} is outside the bed "
                             f"(X {bed.xmin:g}..{bed.xmax:g} Y {bed.ymin:g}..{bed.ymax:g} Z ..{bed.zmax:g}): "
                             "the camera cannot see that part of the bed - move the part or check the calibration")
    return Check("capture_pose", True, "capture poses inside the bed")


def calibration_check(cal, error: str | None, lift: float, z: float = 0.2) -> Check:
    if cal is None:
        return Check("calibration", False, error or "no camera calibration")
    try:
        w, h = (int(v) for v in cal.image_size)
        ppm = float(cal.px_per_mm((0.0, 0.0, z + lift), z))
    except Exception as exc:  # noqa: BLE001
        return Check("calibration", False, f"calibration unusable: {exc} - run `clp calibrate` again")
    if not (w > 0 and h > 0) or not (0.5 <= ppm <= 500.0):
        return Check("calibration", False,
                     f"calibration gives {ppm:.2f} px/mm on the layer at {w}x{h} (expected 0.5..500): run `clp calibrate` again")
    return Check("calibration", True, f"calibration {w}x{h}, {ppm:.1f} px/mm on the layer")


async def probe_camera(camera, cal, timeout: float) -> Check:
    """One frame now: it comes within `timeout`, has the calibration's size and is not black."""
    import asyncio

    from ...control.steps import frame_problem
    t = time.monotonic()
    try:
        frame = await asyncio.wait_for(camera.capture(t, timeout), timeout + 0.5)
    except asyncio.TimeoutError:
        return Check("camera", False, f"the camera gave no frame within {timeout:g} s")
    except Exception as exc:  # noqa: BLE001 - CameraError or anything the source raised
        return Check("camera", False, f"the camera does not answer: {exc}")
    problem = frame_problem(frame, cal)
    if problem:
        return Check("camera", False, f"the camera answers but {problem}")
    return Check("camera", True, f"camera answered in {time.monotonic() - t:.2f} s")


def run_checks(pf, settings: dict, bed: BedLimits | None, cal, cal_error: str | None, lift: float) -> list[Check]:
    """Every check that needs no camera frame."""
    checks = [hooks_check(pf)]
    checks += config_checks(settings, bool(getattr(pf, "uses_arcs", False)), bool(getattr(pf, "uses_fw_retract", False)))
    if bed is None:
        checks.append(Check("bed_limits", False, "Klipper's axis limits could not be read"))
    else:
        w = wipe_check(pf.data, bed)
        if w is not None:
            checks.append(w)
    checks.append(calibration_check(cal, cal_error, lift))
    if cal is not None and bed is not None and checks[-1].ok:
        checks.append(pose_check(pf.layers, cal, bed, lift))
    return checks


def summary(checks: list[Check]) -> dict:
    failed = [c for c in checks if not c.ok]
    return {"ok": not failed, "checks": [c.to_dict() for c in checks],
            "failed": [c.name for c in failed],
            "message": ("preflight OK: " + ", ".join(c.name for c in checks)) if not failed else
                       "preflight failed (" + ", ".join(c.name for c in failed) + "): inspection is off for this print, the print goes on"}


async def check_session(sess, settings: dict, bed: BedLimits | None, probe_timeout: float) -> dict:
    """Preflight of one print's session (after `sess.open()`, on the worker loop).
    A failure turns the session's controller off for the whole print."""
    import asyncio

    pol = sess.opts.policy()
    ctl = sess.controller
    cal = getattr(ctl, "calibration", None)
    checks: list[Check] = []
    if sess.pf is not None:
        checks = await asyncio.to_thread(run_checks, sess.pf, settings, bed, cal, sess.error, pol.lift_mm)
    else:
        checks = [Check("gcode", False, sess.error or "the file could not be read")]
    if ctl is not None and cal is not None:
        if sess.scene is not None:
            checks.append(Check("camera", True, "camera: sim (simulated, not probed)"))
        else:
            checks.append(await probe_camera(sess.camera, cal, probe_timeout))
    out = summary(checks)
    # What the reader forgave (a placeholder Klipper will stop at, a file cut short): said at
    # print start whatever the checks say; they never turn inspection off.
    out["warnings"] = list(getattr(sess.pf, "warnings", None) or [])
    if not out["ok"] and ctl is not None:
        ctl.set_enabled(False)
    return out
