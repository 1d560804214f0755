"""`clp replay DIR`: re-run detection and the decision on the frames a print recorded.

Tuning without printing: the frames of a past print (simulated or real) are
judged again with other settings (decision threshold, threshold mode, defect
size limits, or a named profile), and each layer says what would have changed:
corrected or not, defects found or lost. Needs, per frame, the capture pose and
the crop box (report.json `captures`), the calibration (`settings.calibration`,
camera.yaml beside the report) and the layer's outline (report.json `loops`,
else the G-code the report names, or `--gcode`).

The same frames are also judged with the *recorded* settings (the baseline):
JPEG frames are not the live frames, so a difference the baseline already shows
is the recording's, not the new settings'.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from ..errors import ClpError
from ..gcode.model import Loop
from ..report import (REPLAY_HTML, gcode_path, layer_rows, lenient_float, load_calibration, load_print_file, load_report,
                      pose_of, write_replay_html)
from ..vision.camera import CameraModel

if TYPE_CHECKING:
    from ..control.policy import Policy

NAME = "replay"
HELP = "re-judge a past print's frames with other detection settings: what would have changed, per layer"

MATCH_MM = 1.0   # a defect found again within this distance is the same defect


def add_arguments(p) -> None:
    p.add_argument("dir", metavar="DIR", help="the report folder a print wrote (report.json and its frames)")
    p.add_argument("--threshold", type=int, metavar="N", help="decision threshold: correct a layer with N or more defects")
    p.add_argument("--mode", choices=("fixed", "auto"), help="detection threshold mode")
    p.add_argument("--gray-threshold", type=float, metavar="G", help="fixed mode: gray level 0..255 below which a pixel is dark")
    p.add_argument("--min-defect-mm", type=float, metavar="X", help="smallest defect counted (equivalent diameter, mm)")
    p.add_argument("--max-defect-mm", type=float, metavar="X", help="largest defect counted (equivalent diameter, mm)")
    p.add_argument("--detect-preset", choices=("default", "paper"), help="start from a detection preset instead of the recorded settings")
    p.add_argument("--profile", metavar="NAME", help="start from a named controller profile instead of the recorded settings")
    p.add_argument("--profiles", metavar="FILE", help="profiles file for --profile (default: the bundled one)")
    p.add_argument("--gcode", metavar="FILE", help="the printed G-code, when the report does not carry the outlines")
    p.add_argument("--calibration", metavar="CAL.yaml", help="camera calibration, when the report folder has none")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--html", action="store_true", help=f"also write {REPLAY_HTML} in the report folder")


# ---------------------------------------------------------------- settings
def _policy_cls() -> type[Policy]:
    from ..control.policy import Policy

    return Policy


def recorded_policy(rep: dict) -> Policy:
    """The policy the print ran with (report.json settings); unknown keys ignored."""
    Policy = _policy_cls()
    s = rep.get("settings") if isinstance(rep.get("settings"), dict) else {}
    known = {f.name for f in dataclasses.fields(Policy)}
    d = {k: v for k, v in s.items() if k in known and v is not None}
    try:
        return Policy.from_dict(d)
    except ClpError as exc:
        raise ClpError(f"report.json settings: {exc}") from None


def replay_policy(base, profile: str | None = None, profiles: str | None = None, threshold: int | None = None,
                  detect: dict | None = None, detect_preset: str | None = None):
    """The policy to replay with: a profile or the recorded one, then the overrides."""
    Policy = _policy_cls()
    pol = Policy.from_profile(profile, path=profiles) if profile else base
    over: dict[str, Any] = {}
    if threshold is not None:
        over["threshold"] = threshold
    det = dict(pol.detect)
    if detect_preset:
        from ..vision.detect import DetectSettings

        preset, plain = DetectSettings.preset(detect_preset), DetectSettings()
        # only what the preset changes, so the report shows the difference
        det = {f.name: getattr(preset, f.name) for f in dataclasses.fields(preset)
               if getattr(preset, f.name) != getattr(plain, f.name)}
    det.update({k: v for k, v in (detect or {}).items() if v is not None})
    over["detect"] = det
    pol = Policy.from_dict({k: v for k, v in over.items() if k != "detect"}, base=pol)
    pol.detect = det
    pol.validate_detect()
    if (detect or {}).get("threshold") is not None and getattr(pol.detect_settings(), "mode", "fixed") != "fixed":
        raise ClpError("--gray-threshold is the fixed mode's gray level, but these settings use mode auto: add --mode fixed")
    return pol


# ---------------------------------------------------------------- geometry
class Outlines:
    """Each layer's external-perimeter loops: recorded in report.json, else from the G-code."""

    def __init__(self, rep: dict, report_dir: Path, gcode: str | None) -> None:
        self.rep_layers = {r.index: r for r in layer_rows(rep)}
        self.pf = None
        self.source = "report.json"
        self._cov: dict = {}
        if all(r.loops for r in self.rep_layers.values()):
            # outlines recorded; the G-code, when found, still gives where the lines were laid (coverage)
            path = Path(gcode) if gcode else gcode_path(rep, report_dir)
            if path is not None and path.is_file():
                try:
                    self.pf = load_print_file(path)
                except ClpError:
                    self.pf = None
        else:
            path = Path(gcode) if gcode else gcode_path(rep, report_dir)
            if gcode and not Path(gcode).is_file():
                raise ClpError(f"{gcode}: no such G-code file")
            if path is None and any(r.loops for r in self.rep_layers.values()):
                return      # some layers carry their outlines: the others are reported as not replayable
            if path is None:
                named = rep.get("gcode") or rep.get("file") or "the printed file"
                raise ClpError(f"report.json does not carry the layers' outlines and the G-code ({named}) is not found: "
                               "pass --gcode FILE (the file that was printed)")
            self.pf = load_print_file(path)
            if self.pf is None:
                raise ClpError(f"{path}: could not index the G-code (not a sliced G-code file?)")
            self.source = str(path)

    def loops(self, index: int, z: float | None) -> list[Loop] | None:
        row = self.rep_layers.get(index)
        if row is not None and row.loops:
            return [Loop(points=np.asarray(p, float)) for p in row.loops]
        lay = self._layer(index, z)
        if lay is None:
            return None
        return [lp for lp in lay.loops if len(lp.points) >= 3]

    def _layer(self, index: int, z: float | None):
        if self.pf is None:
            return None
        layers = self.pf.layers
        if 1 <= index <= len(layers) and (z is None or abs(layers[index - 1].z - z) < 0.02 + 1e-9):
            return layers[index - 1]
        if z is not None:
            best = min(layers, key=lambda l: abs(l.z - z), default=None)
            if best is not None and abs(best.z - z) < 0.02 + 1e-9:
                return best
        return None

    def coverage(self, index: int, z: float | None) -> dict | None:
        """Where the layer's lines were laid (the controller's `coverage`), when the G-code is at hand:
        keyword arguments for detect()."""
        lay = self._layer(index, z)
        if lay is None:
            return None
        if lay.index not in self._cov:
            from ..control.steps import coverage_moves
            self._cov[lay.index] = {"coverage": coverage_moves(self.pf, lay), "layer_height": lay.height,
                                    "filament_diameter": self.pf.filament_diameter}
        return self._cov[lay.index]


def cropped_camera(cam: CameraModel, roi, size: tuple[int, int] | None = None) -> CameraModel:
    """The camera as seen through a crop: principal point shifted, image size = the crop
    (`size`, the saved image's width and height, when known: the box may have been clipped).
    Projection into the crop is then exact (distortion acts before the intrinsics)."""
    if roi is None:
        return cam
    x0, y0, x1, y1 = (int(v) for v in roi)
    K = np.array(cam.camera_matrix, float).copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    return CameraModel(size or (x1 - x0, y1 - y0), K, np.array(cam.dist_coeffs, float),
                       np.array(cam.T_camera_nozzle, float), dict(cam.extra), cam.source)


@dataclass
class Shot:
    frame: str
    pass_no: int
    pose: tuple[float, float, float] | None
    roi: tuple[int, int, int, int] | None   # None: the full frame


def _tag_pass(name: str) -> tuple[str, int]:
    tag = Path(name).stem.rsplit("_", 1)[-1].lower()
    if tag == "raw":
        return "crop", 0
    if tag == "full":
        return "full", 0
    if tag.startswith("p") and tag[1:].isdigit():
        return "crop", int(tag[1:])
    return "crop", 0


def _roi(v: Any) -> tuple[int, int, int, int] | None | bool:
    """A crop box (x0, y0, x1, y1), None for a full frame, False when malformed."""
    if v is None:
        return None
    if isinstance(v, (list, tuple)) and len(v) == 4 and all(lenient_float(c) is not None for c in v):
        x0, y0, x1, y1 = (int(lenient_float(c)) for c in v)
        if x1 > x0 >= 0 and y1 > y0 >= 0:
            return (x0, y0, x1, y1)
    return False


def shots_of(lay: dict) -> list[Shot]:
    """One frame per inspection: the full frame where there is one, else the crop."""
    pose = pose_of(lay.get("pose"))
    out: dict[int, Shot] = {}
    caps = lay.get("captures") if isinstance(lay.get("captures"), list) else []
    if caps:
        for c in caps:
            if not isinstance(c, dict) or not isinstance(c.get("frame"), str) or "roi" not in c:
                continue
            roi = _roi(c.get("roi"))
            if roi is False:
                continue        # a crop box we cannot read: the frame cannot be placed
            shot = Shot(c["frame"], int(lenient_float(c.get("pass"), 0) or 0), pose_of(c.get("pose")) or pose, roi)
            if shot.pass_no not in out or shot.roi is None:
                out[shot.pass_no] = shot
    else:
        # No capture geometry: only full frames can be placed (a crop's offset is unknown).
        for name in lay.get("frames") or []:
            if isinstance(name, str):
                kind, p = _tag_pass(name)
                if kind == "full" and pose is not None:
                    out[p] = Shot(name, p, pose, None)
    return [out[k] for k in sorted(out)]


# ---------------------------------------------------------------- the replay
def _match(a: list[dict], b: list[dict], r: float = MATCH_MM) -> tuple[list[dict], list[dict]]:
    """(in a but not b, in b but not a): greedy nearest matching within r mm."""
    used: set[int] = set()
    only_a = []
    for d in a:
        best, bd = None, r
        for j, e in enumerate(b):
            if j in used:
                continue
            dist = math.hypot(d["x_mm"] - e["x_mm"], d["y_mm"] - e["y_mm"])
            if dist <= bd:
                best, bd = j, dist
        if best is None:
            only_a.append(d)
        else:
            used.add(best)
    return only_a, [e for j, e in enumerate(b) if j not in used]


def _defects(det) -> list[dict]:
    return [{"x_mm": round(float(d.x_mm), 3), "y_mm": round(float(d.y_mm), 3), "area_mm2": round(float(d.area_mm2), 4)}
            for d in det.defects]


def judge(image: np.ndarray, loops, z: float, cam: CameraModel, shot: Shot, settings,
          coverage: dict | None = None, keep: list | None = None) -> tuple[int | None, list[dict], str]:
    """(count, defects, quality); `keep`: a list the Detection is appended to (for learning)."""
    from ..vision.detect import detect

    det = detect(image, loops, z, cropped_camera(cam, shot.roi, (image.shape[1], image.shape[0])), shot.pose, settings,
                 **(coverage or {}))
    if keep is not None:
        keep.append(det)
    if not det.judged:
        return None, [], det.quality
    return int(det.count), _defects(det), "ok"


def replay_choice(pol, det, outlines: Outlines, index: int, z: float | None, pose=None) -> dict:
    """The correction the controller would choose with `pol` on this detection (control/correction.py):
    mode and why, and whether the re-inspection would be skipped. The cost share and the seal rule
    need the layer's toolpath: without the G-code only the registration rule is replayed. `pose`: the
    layer's capture pose (the record's), where a local pass ends its tour as in the print."""
    from ..control import correction

    defects = _defects(det) + [{"x_mm": round(float(g.x_mm), 3), "y_mm": round(float(g.y_mm), 3),
                                "area_mm2": round(float(g.length_mm) * float(g.width_mm), 4), "kind": "gap",
                                "length_mm": float(g.length_mm), "width_mm": float(g.width_mm),
                                "angle_deg": getattr(g, "angle_deg", None)} for g in (getattr(det, "gaps", None) or [])]
    under = getattr(det, "underextrusion", None)
    if under is not None and under.flagged:       # grooves along the lines (vision/grooves.py), as the controller lists it
        defects.append(under.as_defect())
    reg = getattr(det, "registration", None)
    lay = outlines._layer(index, z)
    if lay is None:
        info = correction.precheck(pol, defects, reg, None, None)
        info["reinspect"] = "not replayed: no G-code (pass --gcode FILE)"
    else:
        nxt = tuple(float(v) for v in pose[:3]) if pose is not None and len(pose) >= 3 else None
        _, info = correction.plan_pass(outlines.pf, lay, pol, defects, reg, (), None, None, nxt)
        skip = correction.skip_reinspect(pol, info, defects, outlines.pf.line_width)
        info["reinspect"] = f"skipped: {skip}" if skip else "done"
    return {k: v for k, v in info.items() if k not in ("patches_points", "clearance_mm")}


def replay_layer(lay: dict, report_dir: Path, cam: CameraModel, outlines: Outlines, base, new, looks=None) -> dict:
    """`looks`: (base, new) NormalLook learners replaying the print's learned normal look, in layer order."""
    row = next(iter(layer_rows({"layers": [lay]})))
    recorded_defects = row.defects
    rec = {"judged": row.judged, "defects": row.before, "corrected": row.corrected, "passes": row.passes,
           "defects_after": row.after if row.corrected else None,
           "would_correct": bool(lay.get("would_correct", row.corrected))}
    out: dict[str, Any] = {"index": row.index, "z": row.z, "recorded": rec, "frames": []}
    shots = shots_of(lay)
    if row.skipped:
        return {**out, "change": "not replayable", "note": f"not inspected in the print ({row.skipped})"}
    if not shots or shots[0].pass_no != 0:
        note = "no frame of the first inspection" if row.judged else (row.error or "not judged in the print")
        if shots == [] and row.frames and row.judged:
            note = "frames without capture geometry (pose and crop box not recorded)"
        return {**out, "change": "not replayable", "note": note}
    loops = outlines.loops(row.index, row.z)
    if not loops:
        return {**out, "change": "not replayable", "note": "no outline for this layer (pass --gcode FILE)"}
    b_set, n_set = base.detect_settings(), new.detect_settings()
    if looks is not None:
        b_set, n_set = looks[0].settings(b_set), looks[1].settings(n_set)
    kept_b, kept_n = [], []
    cov = outlines.coverage(row.index, row.z)
    b_cov = cov if getattr(base, "coverage", False) else None
    n_cov = cov if getattr(new, "coverage", False) else None
    counts_base, counts_new, defects_new, quality = [], [], [], []
    for shot in shots:
        img = cv2.imread(str(report_dir / shot.frame), cv2.IMREAD_COLOR)
        if img is None or shot.pose is None:
            cb, cn, dn, q = None, None, [], "frame missing" if img is None else "no pose recorded"
        else:
            cb, _, _ = judge(img, loops, row.z, cam, shot, b_set, b_cov, kept_b)
            cn, dn, q = judge(img, loops, row.z, cam, shot, n_set, n_cov, kept_n)
        counts_base.append(cb)
        counts_new.append(cn)
        defects_new.append(dn)
        quality.append(q)
        out["frames"].append(shot.frame)
    first = counts_new[0]
    if looks is not None:   # the first inspection teaches the normal look, as in the print
        for lk, kept, c, pol in ((looks[0], kept_b, counts_base[0], base), (looks[1], kept_n, first, new)):
            if kept and c is not None:
                lk.update(kept[0], row.index, clean=c == 0 or (getattr(pol, "shadow", False) and c < pol.threshold))
    rep_new: dict[str, Any] = {"judged": first is not None, "defects": first, "quality": quality[0],
                               "located": defects_new[0]}
    out["baseline"] = {"defects": counts_base[0], "after": counts_base[1:]}
    if first is None:
        out.update(replay=rep_new, change="not replayable", note=f"frame not judged: {quality[0]}")
        return out
    # Decisions are compared, not what was sent: a shadow print records what it would have corrected.
    would = first >= new.threshold
    was = rec["would_correct"]
    # Passes: only the recorded ones can be replayed (each has its frame after ironing).
    after, passes, more = None, 0, False
    if would:
        if row.corrected and len(counts_new) > 1:
            for k, c in enumerate(counts_new[1:], start=1):
                passes, after = k, c
                if c is None or c < new.threshold or k >= new.max_passes:
                    break
            more = after is not None and after >= new.threshold and passes < new.max_passes
        else:
            passes = 1
    rep_new.update(corrected=would, passes=passes, defects_after=after, more_passes_wanted=more)
    rec["correction"] = [{k: v for k, v in c.items() if k not in ("patches_points", "clearance_mm")}
                         for c in lay.get("corrections") or []]
    if would and kept_n:
        rep_new["correction"] = replay_choice(new, kept_n[0], outlines, row.index, row.z, lay.get("pose"))
    found, lost = _match(defects_new[0], recorded_defects[0] if recorded_defects else [])
    out.update(replay=rep_new, found=found, lost=lost)
    if would and not was:
        out["change"], out["note"] = "newly corrected", "the print did not iron this layer: no frame after ironing"
    elif was and not would:
        out["change"], out["note"] = "no longer corrected", ""
    else:
        out["change"], out["note"] = "same", ""
        if more:
            out["note"] = "would iron again: more passes than the print ran"
    was_mode = rec["correction"][0]["mode"] if rec["correction"] else None
    now_mode = (rep_new.get("correction") or {}).get("mode")
    if out["change"] == "same" and was_mode and now_mode and was_mode != now_mode:
        out["note"] = (out["note"] + "; " if out["note"] else "") + f"ironing {was_mode} -> {now_mode}: {rep_new['correction']['why']}"
    # A change the print's own settings already make on the saved frame comes from the
    # recording (JPEG), not from the new settings: say so.
    cb = counts_base[0]
    out["from_recording"] = out["change"] != "same" and cb is not None and (cb >= base.threshold) != was
    if out["from_recording"]:
        out["note"] = (f"the saved frame gives {cb} with the print's own settings (recorded: {row.before}): "
                       "this change comes from the recording, not from the settings")
    return out


def _guarded(lay: dict, report_dir: Path, cam, outlines, base, new, looks=None) -> dict:
    """One layer's replay; a record it cannot use makes that layer not replayable, never the run fail."""
    try:
        return replay_layer(lay, report_dir, cam, outlines, base, new, looks)
    except (ClpError, ValueError, TypeError, KeyError, IndexError, cv2.error) as exc:
        return {"index": lenient_float(lay.get("index")), "z": lenient_float(lay.get("z")), "recorded": {}, "frames": [],
                "change": "not replayable", "note": f"unusable record: {type(exc).__name__}: {exc}"}


def replay(report_dir: str | os.PathLike, policy=None, gcode: str | None = None, calibration: str | None = None,
           **overrides) -> dict:
    """Replay a report folder; `policy` (or `overrides` for replay_policy) gives the new settings."""
    d = Path(report_dir)
    rep = load_report(d)
    base = recorded_policy(rep)
    new = policy or replay_policy(base, **overrides)
    cam = load_calibration(rep, d, calibration)
    outlines = Outlines(rep, d, gcode)
    from ..vision.look import NormalLook

    looks = (NormalLook(), NormalLook())   # the normal look is learned again in print order, as the print did
    layers = [_guarded(lay, d, cam, outlines, base, new, looks) for lay in rep.get("layers") or [] if isinstance(lay, dict)]
    done = [l for l in layers if l["change"] != "not replayable"]
    s = {
        "layers": len(layers),
        "replayed": len(done),
        "not_replayable": len(layers) - len(done),
        "corrected_recorded": sum(1 for l in done if l["recorded"]["would_correct"]),
        "corrected_replay": sum(1 for l in done if l["replay"]["corrected"]),
        "newly_corrected": sum(1 for l in done if l["change"] == "newly corrected"),
        "no_longer_corrected": sum(1 for l in done if l["change"] == "no longer corrected"),
        "defects_recorded": sum(l["recorded"]["defects"] or 0 for l in done),
        "defects_baseline": sum(l["baseline"]["defects"] or 0 for l in done),
        "defects_replay": sum(l["replay"]["defects"] or 0 for l in done),
        "defects_found": sum(len(l["found"]) for l in done),
        "defects_lost": sum(len(l["lost"]) for l in done),
        "baseline_agrees": sum(1 for l in done if l["baseline"]["defects"] == l["recorded"]["defects"]),
        "changes_from_recording": sum(1 for l in done if l.get("from_recording")),
    }
    return {"report": str(d), "file": rep.get("file"), "outlines": outlines.source,
            "recorded_settings": {"threshold": base.threshold, "detect": dict(base.detect), "profile": base.profile},
            "replay_settings": {"threshold": new.threshold, "detect": dict(new.detect), "profile": new.profile,
                                "max_passes": new.max_passes},
            "normal_look": {"baseline": looks[0].to_dict(), "replay": looks[1].to_dict()},
            "layers": layers, "summary": s}


# ---------------------------------------------------------------- command
def _table(res: dict) -> str:
    s = res["summary"]
    rs, ns = res["recorded_settings"], res["replay_settings"]
    lines = [f"replay of {res['report']} ({s['replayed']} of {s['layers']} layers have frames to judge)",
             f"  settings: threshold {rs['threshold']} -> {ns['threshold']}; detect {json.dumps(rs['detect'])} -> {json.dumps(ns['detect'])}",
             f"  layers corrected: {s['corrected_recorded']} recorded -> {s['corrected_replay']} "
             f"(+{s['newly_corrected']} newly, -{s['no_longer_corrected']} no longer)",
             f"  defects at first inspection: {s['defects_recorded']} recorded, {s['defects_baseline']} re-judged with the recorded settings, "
             f"{s['defects_replay']} with the new ({s['defects_found']} found, {s['defects_lost']} lost)"]
    if s["changes_from_recording"]:
        lines.append(f"  {s['changes_from_recording']} change(s) marked * come from the saved frames themselves (JPEG): "
                     "the print's own settings give them too")
    changed = [l for l in res["layers"] if l["change"] in ("newly corrected", "no longer corrected")]
    if changed:
        lines.append("  layer      z  recorded  baseline  replay  change")
        for l in changed:
            star = " *" if l.get("from_recording") else ""
            lines.append(f"  {l['index']:5d} {l['z'] or 0:6.2f}  {l['recorded']['defects']!s:>8}  {l['baseline']['defects']!s:>8}"
                         f"  {l['replay']['defects']!s:>6}  {l['change']}{star}")
    else:
        lines.append("  no layer's decision changes")
    return "\n".join(lines)


def run(args) -> int:
    detect = {"mode": args.mode, "threshold": args.gray_threshold,
              "min_defect_mm": args.min_defect_mm, "max_defect_mm": args.max_defect_mm}
    res = replay(args.dir, gcode=args.gcode, calibration=args.calibration, threshold=args.threshold,
                 detect=detect, detect_preset=args.detect_preset, profile=args.profile, profiles=args.profiles)
    if args.html:
        res["html"] = str(write_replay_html(args.dir, res))
    if args.json:
        json.dump(res, sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        print(_table(res))
        if args.html:
            print(f"  page: {res['html']}")
    return 0
