"""Reading a print's report.json leniently: a missing or odd field is "not recorded", never a crash."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ClpError
from .common import REPORT_JSON, STEP_COLOURS, STEPS, lenient_int, lenient_float

def load_report(report_dir: str | os.PathLike) -> dict:
    """report.json of a print's folder, or a one-line ClpError saying what to do."""
    d = Path(report_dir)
    if not d.is_dir():
        raise ClpError(f"{d} is not a folder: pass the report folder a print wrote (it holds report.json)")
    path = d / REPORT_JSON
    if not path.is_file():
        subs = sorted(p.name for p in d.iterdir() if p.is_dir() and (p / REPORT_JSON).is_file())
        if subs:
            raise ClpError(f"{d} has no {REPORT_JSON} itself; it holds the report folders {', '.join(subs)}: pass one of them "
                           f"(e.g. {d / subs[0]})")
        raise ClpError(f"{d} has no {REPORT_JSON}: pass the folder `clp simulate --report DIR` or a print wrote")
    try:
        with open(path, "r", encoding="utf-8") as fh:
            rep = json.load(fh)
    except json.JSONDecodeError as exc:
        raise ClpError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno}): the print may have been cut short") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ClpError(f"{path}: cannot read it: {exc}") from None
    if not isinstance(rep, dict) or not isinstance(rep.get("layers", []), list):
        raise ClpError(f"{path}: expected an object with a `layers` list (the controller's report format)")
    return rep


def _defect_list(items: Any) -> list[dict]:
    out = []
    for d in items or []:
        if isinstance(d, dict):
            x, y = lenient_float(d.get("x_mm")), lenient_float(d.get("y_mm"))
            if x is not None and y is not None:
                item = {"x_mm": x, "y_mm": y, "area_mm2": lenient_float(d.get("area_mm2"), 0.0)}
                if d.get("kind") == "underextrusion":
                    continue     # layer-wide (grooves along the lines): no spot to draw; LayerRow.grooves
                if d.get("kind") == "gap":
                    item["kind"] = "gap"
                out.append(item)
    return out


def pass_defects(layer: dict) -> list[list[dict]]:
    """The layer's located defects per inspection (index 0: before any correction).

    Accepts `defects` as a list of per-pass lists, or a flat list whose items
    carry `pass`; or `inspections` / `passes_detail` as [{pass, defects}]."""
    for key in ("inspections", "passes_detail", "pass_defects"):
        seq = layer.get(key)
        if isinstance(seq, list) and seq and isinstance(seq[0], dict) and "defects" in seq[0]:
            ordered = sorted(seq, key=lambda p: lenient_int(p.get("pass"), 0))
            return [_defect_list(p.get("defects")) for p in ordered]
        if isinstance(seq, list) and seq and isinstance(seq[0], list):
            return [_defect_list(p) for p in seq]
    seq = layer.get("defects")
    if isinstance(seq, list) and seq:
        if all(isinstance(p, dict) and isinstance(p.get("defects"), list) for p in seq):
            # the controller's record: [{"pass": p, "count": n, "defects": [...]}, ...]
            ordered = sorted(seq, key=lambda p: lenient_int(p.get("pass"), 0))
            return [_defect_list(p["defects"]) for p in ordered]
        if all(isinstance(p, list) for p in seq):
            return [_defect_list(p) for p in seq]
        if all(isinstance(p, dict) for p in seq):
            by_pass: dict[int, list] = {}
            for d in seq:
                by_pass.setdefault(lenient_int(d.get("pass"), 0), []).append(d)
            n = max(by_pass) + 1
            return [_defect_list(by_pass.get(i, [])) for i in range(n)]
    return []


@dataclass
class LayerRow:
    index: int
    z: float | None
    judged: bool
    before: int | None
    after: int | None
    passes: int
    corrected: bool
    escalated: bool
    frames: list[str]
    durations: dict[str, float]
    added_s: float
    defects: list[list[dict]]
    error: str = ""
    loops: list[np.ndarray] = field(default_factory=list)
    skipped: str = ""
    pose: tuple[float, float, float] | None = None
    captures: dict[str, dict] = field(default_factory=dict)   # frame name -> {"pass", "pose", "roi"}
    would_correct: bool = False    # over the threshold (what a shadow print would have ironed)
    registration: dict | None = None   # the first inspection's outline correction (vision/register.py)
    holes: int | None = None       # round holes at the first inspection
    gaps: list[list[dict]] = field(default_factory=list)   # thin gaps per inspection: {x_mm, y_mm, length_mm, width_mm, angle_deg, weight}
    tally: int | None = None       # what the decision weighed at the first inspection: holes + the gaps' weights
    look: dict | None = None       # the first inspection's normal-look statistics (tail, texture, learned)
    grooves: dict | None = None    # the first inspection's groove test (underextrusion: depth, flagged, weight, ...)

    @property
    def flagged(self) -> bool:
        """Shown first in the layer table: ironed, over the threshold, escalated, or no verdict."""
        return self.corrected or self.would_correct or self.escalated or (not self.judged and not self.skipped)
    ironing: list[tuple[str, str]] = field(default_factory=list)   # per pass: (mode, why) from `corrections`
    predicted: bool = False        # defects_after is the seal rule's prediction (re-inspection skipped)


def loops_of(layer: dict) -> list[np.ndarray]:
    out = []
    for lp in layer.get("loops") or []:
        pts = lp.get("points") if isinstance(lp, dict) else lp
        try:
            a = np.asarray(pts, dtype=float).reshape(-1, 2)
        except (TypeError, ValueError):
            continue
        if len(a) >= 3 and np.isfinite(a).all():
            out.append(a)
    return out


def _frame_name(f: Any) -> str | None:
    if isinstance(f, str):
        return f
    if isinstance(f, dict):
        for k in ("file", "frame", "path", "name"):
            if isinstance(f.get(k), str):
                return f[k]
    return None


def pose_of(v: Any) -> tuple[float, float, float] | None:
    if isinstance(v, (list, tuple)) and len(v) == 3 and all(lenient_float(c) is not None for c in v):
        return (float(v[0]), float(v[1]), float(v[2]))
    return None


def registration_of(v: Any) -> dict | None:
    """An inspection's outline correction with its numbers checked; None when not recorded."""
    if not isinstance(v, dict):
        return None
    out: dict[str, Any] = {k: lenient_float(v.get(k)) for k in ("dx_mm", "dy_mm", "deg", "scale", "fit", "shift_mm")}
    if all(x is None for x in out.values()):
        return None
    if out["shift_mm"] is None and out["dx_mm"] is not None and out["dy_mm"] is not None:
        out["shift_mm"] = float(np.hypot(out["dx_mm"], out["dy_mm"]))
    out["ok"] = bool(v.get("ok", True))
    out["note"] = str(v.get("note") or "")
    return out


def gaps_of(items: Any) -> list[dict]:
    """Thin gaps of an inspection (those with a length and a width), longest first."""
    out = []
    for g in items if isinstance(items, list) else []:
        if not isinstance(g, dict):
            continue
        length, width = lenient_float(g.get("length_mm")), lenient_float(g.get("width_mm"))
        if length is None or width is None:
            continue
        out.append({"x_mm": lenient_float(g.get("x_mm")), "y_mm": lenient_float(g.get("y_mm")), "length_mm": length,
                    "width_mm": width, "angle_deg": lenient_float(g.get("angle_deg")),
                    "weight": lenient_int(g.get("weight"))})
    return sorted(out, key=lambda g: -g["length_mm"])


def _inspections(lay: dict) -> list[dict]:
    seq = lay.get("inspections")
    if not isinstance(seq, list):
        return []
    ins = [p for p in seq if isinstance(p, dict)]
    return sorted(ins, key=lambda p: lenient_int(p.get("pass"), 0) or 0)


def layer_rows(rep: dict) -> list[LayerRow]:
    rows = []
    for i, lay in enumerate(rep.get("layers") or []):
        if not isinstance(lay, dict):
            continue
        dur = lay.get("durations_s") if isinstance(lay.get("durations_s"), dict) else {}
        durations = {str(k): v for k, v in ((k, lenient_float(v)) for k, v in dur.items()) if v is not None}
        defects = pass_defects(lay)
        before = lenient_int(lay.get("defects_before"))
        if before is None and defects:
            before = len(defects[0])
        after = lenient_int(lay.get("defects_after"))
        if "defects_after" not in lay and defects:   # an explicit null: re-inspection failed, unknown
            after = len(defects[-1])
        judged = bool(lay.get("judged", before is not None))
        ins = _inspections(lay)
        first = ins[0] if ins else {}
        look = first.get("normal_look") if isinstance(first.get("normal_look"), dict) else None
        rows.append(LayerRow(
            index=lenient_int(lay.get("index"), i + 1),
            z=lenient_float(lay.get("z")),
            judged=judged,
            before=before if judged else None,
            after=after if judged else None,
            passes=lenient_int(lay.get("passes"), 0) or 0,
            corrected=bool(lay.get("corrected", False)),
            escalated=bool(lay.get("escalated", False)),
            frames=[n for n in (_frame_name(f) for f in lay.get("frames") or []) if n],
            durations=durations,
            added_s=lenient_float(lay.get("added_time_s"), sum(durations.values())) or 0.0,
            defects=defects,
            error=str(lay.get("error") or lay.get("failure") or ""),
            loops=loops_of(lay),
            skipped=str(lay.get("skipped") or ""),
            pose=pose_of(lay.get("pose")),
            captures={c["frame"]: c for c in lay.get("captures") or [] if isinstance(c, dict) and isinstance(c.get("frame"), str)},
            would_correct=bool(lay.get("would_correct", lay.get("corrected", False))),
            registration=registration_of(first.get("registration")),
            holes=lenient_int(first.get("holes")),
            gaps=[gaps_of(p.get("gaps")) for p in ins] if any("gaps" in p for p in ins) else [],
            tally=lenient_int(first.get("tally")),
            look=look,
            grooves=first.get("underextrusion") if isinstance(first.get("underextrusion"), dict) else None,
            ironing=[(str(c.get("mode") or ""), str(c.get("why") or "")) for c in lay.get("corrections") or []
                     if isinstance(c, dict)] if isinstance(lay.get("corrections"), list) else [],
            predicted=bool(lay.get("defects_after_predicted", False)),
        ))
    return rows


def remaining_defects(r: LayerRow) -> list[dict]:
    """Located defects the layer kept: the last inspection's (after ironing, or the only one)."""
    if not r.judged or not r.defects:
        return []
    if r.corrected and len(r.defects) == 1 and r.after == 0:
        return []   # re-inspection skipped by the seal rule: its predicted count after is 0
    return r.defects[-1] if r.corrected else r.defects[0]


def summary_of(rep: dict, rows: list[LayerRow]) -> dict:
    """The paper-style figures; report.json's own summary wins where it has them."""
    s = rep.get("summary") if isinstance(rep.get("summary"), dict) else {}
    inspected = sum(1 for r in rows if r.judged)
    corrected = sum(1 for r in rows if r.corrected)
    remaining = sum((r.after if r.corrected else r.before) or 0 for r in rows if r.judged)
    added = sum(r.added_s for r in rows)
    out = {
        "layers": lenient_int(s.get("layers"), len(rows)),
        "inspected": lenient_int(s.get("inspected"), inspected),
        "corrected_layers": lenient_int(s.get("corrected_layers"), corrected),
        "defects_found": lenient_int(s.get("defects_detected"), sum(r.before or 0 for r in rows)),
        "defects_remaining": lenient_int(s.get("defects_remaining"), remaining),
        "escalated": lenient_int(s.get("escalated_layers"), sum(1 for r in rows if r.escalated)),
        "not_judged": lenient_int(s.get("not_judged"), sum(1 for r in rows if not r.judged and not r.skipped)),
        "skipped": sum(1 for r in rows if r.skipped),
        "passes": lenient_int(s.get("passes"), sum(r.passes for r in rows)),
        "added_time_s": lenient_float(s.get("added_time_s"), added),
        "time_overhead_pct": lenient_float(s.get("time_overhead_pct")),
        "time_open_loop_s": lenient_float(s.get("time_open_loop_s"), lenient_float(s.get("print_time_s"))),
        "time_closed_loop_s": lenient_float(s.get("time_closed_loop_s")),
    }
    if out["time_overhead_pct"] is None and out["time_open_loop_s"]:
        out["time_overhead_pct"] = 100.0 * out["added_time_s"] / out["time_open_loop_s"]
    return out


def decision_threshold(rep: dict) -> float | None:
    s = rep.get("settings") if isinstance(rep.get("settings"), dict) else {}
    pol = s.get("policy") if isinstance(s.get("policy"), dict) else {}
    for src in (pol, s):
        for k in ("threshold", "decision_threshold", "defect_threshold", "min_defects"):
            v = lenient_float(src.get(k))
            if v is not None:
                return v
    return None


def time_totals(rows: list[LayerRow]) -> dict[str, float]:
    totals = {k: 0.0 for k in STEPS}
    for r in rows:
        for k, v in r.durations.items():
            key = k if k in STEP_COLOURS else "other"
            totals[key] = totals.get(key, 0.0) + v
    return {k: v for k, v in totals.items() if v > 0}
