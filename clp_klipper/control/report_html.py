"""The print report a person looks at: `report.html` beside a print's `report.json`.

One self-contained page (no JavaScript, no CDN, no network): a summary with the
paper's figures, defects per layer against height, a heatmap of defect
locations over the part's outline in bed XY, thumbnails of the frames (each a
link to the full frame), and where the added time went. Every chart is inline
SVG written here. Thumbnails are JPEG files in `thumbs/` next to the page.

The controller's `report.json` (issue: the closed loop) is read leniently: a
field that is missing is shown as "not recorded", never a crash.
"""
from __future__ import annotations

import html
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from ..errors import ClpError

REPORT_JSON = "report.json"
REPORT_HTML = "report.html"
REPLAY_HTML = "replay.html"
THUMBS = "thumbs"
ANNOTATED = "annotated"
THUMB_WIDTH = 240

# Chart colours (the browser test looks for BEFORE and AFTER in the screenshot).
BEFORE = "#e8590c"
AFTER = "#1c7ed6"
THRESHOLD = "#495057"
OUTLINE = "#212529"
STEPS = ("move", "settle", "capture", "detect", "correct")
STEP_COLOURS = {"move": "#74c0fc", "settle": "#a9e34b", "capture": "#ffd43b", "detect": "#b197fc",
                "correct": "#ff8787", "other": "#ced4da"}
HEAT = ("#fff5eb", "#fdd0a2", "#fdae6b", "#fd8d3c", "#e6550d", "#a63603")


# ---------------------------------------------------------------- reading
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


def _num(v: Any, default: float | None = None) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return default
    return f if math.isfinite(f) else default


def _int(v: Any, default: int | None = None) -> int | None:
    f = _num(v)
    return default if f is None else int(round(f))


def _defect_list(items: Any) -> list[dict]:
    out = []
    for d in items or []:
        if isinstance(d, dict):
            x, y = _num(d.get("x_mm")), _num(d.get("y_mm"))
            if x is not None and y is not None:
                out.append({"x_mm": x, "y_mm": y, "area_mm2": _num(d.get("area_mm2"), 0.0)})
    return out


def pass_defects(layer: dict) -> list[list[dict]]:
    """The layer's located defects per inspection (index 0: before any correction).

    Accepts `defects` as a list of per-pass lists, or a flat list whose items
    carry `pass`; or `inspections` / `passes_detail` as [{pass, defects}]."""
    for key in ("inspections", "passes_detail", "pass_defects"):
        seq = layer.get(key)
        if isinstance(seq, list) and seq and isinstance(seq[0], dict) and "defects" in seq[0]:
            ordered = sorted(seq, key=lambda p: _int(p.get("pass"), 0))
            return [_defect_list(p.get("defects")) for p in ordered]
        if isinstance(seq, list) and seq and isinstance(seq[0], list):
            return [_defect_list(p) for p in seq]
    seq = layer.get("defects")
    if isinstance(seq, list) and seq:
        if all(isinstance(p, dict) and isinstance(p.get("defects"), list) for p in seq):
            # the controller's record: [{"pass": p, "count": n, "defects": [...]}, ...]
            ordered = sorted(seq, key=lambda p: _int(p.get("pass"), 0))
            return [_defect_list(p["defects"]) for p in ordered]
        if all(isinstance(p, list) for p in seq):
            return [_defect_list(p) for p in seq]
        if all(isinstance(p, dict) for p in seq):
            by_pass: dict[int, list] = {}
            for d in seq:
                by_pass.setdefault(_int(d.get("pass"), 0), []).append(d)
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


def _loops_of(layer: dict) -> list[np.ndarray]:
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


def _pose_of(v: Any) -> tuple[float, float, float] | None:
    if isinstance(v, (list, tuple)) and len(v) == 3 and all(_num(c) is not None for c in v):
        return (float(v[0]), float(v[1]), float(v[2]))
    return None


def layer_rows(rep: dict) -> list[LayerRow]:
    rows = []
    for i, lay in enumerate(rep.get("layers") or []):
        if not isinstance(lay, dict):
            continue
        dur = lay.get("durations_s") if isinstance(lay.get("durations_s"), dict) else {}
        durations = {str(k): v for k, v in ((k, _num(v)) for k, v in dur.items()) if v is not None}
        defects = pass_defects(lay)
        before = _int(lay.get("defects_before"))
        if before is None and defects:
            before = len(defects[0])
        after = _int(lay.get("defects_after"))
        if "defects_after" not in lay and defects:   # an explicit null: re-inspection failed, unknown
            after = len(defects[-1])
        judged = bool(lay.get("judged", before is not None))
        rows.append(LayerRow(
            index=_int(lay.get("index"), i + 1),
            z=_num(lay.get("z")),
            judged=judged,
            before=before if judged else None,
            after=after if judged else None,
            passes=_int(lay.get("passes"), 0) or 0,
            corrected=bool(lay.get("corrected", False)),
            escalated=bool(lay.get("escalated", False)),
            frames=[n for n in (_frame_name(f) for f in lay.get("frames") or []) if n],
            durations=durations,
            added_s=_num(lay.get("added_time_s"), sum(durations.values())) or 0.0,
            defects=defects,
            error=str(lay.get("error") or lay.get("failure") or ""),
            loops=_loops_of(lay),
            skipped=str(lay.get("skipped") or ""),
            pose=_pose_of(lay.get("pose")),
            captures={c["frame"]: c for c in lay.get("captures") or [] if isinstance(c, dict) and isinstance(c.get("frame"), str)},
            would_correct=bool(lay.get("would_correct", lay.get("corrected", False))),
        ))
    return rows


def remaining_defects(r: LayerRow) -> list[dict]:
    """Located defects the layer kept: the last inspection's (after ironing, or the only one)."""
    if not r.judged or not r.defects:
        return []
    return r.defects[-1] if r.corrected else r.defects[0]


def summary_of(rep: dict, rows: list[LayerRow]) -> dict:
    """The paper-style figures; report.json's own summary wins where it has them."""
    s = rep.get("summary") if isinstance(rep.get("summary"), dict) else {}
    inspected = sum(1 for r in rows if r.judged)
    corrected = sum(1 for r in rows if r.corrected)
    remaining = sum((r.after if r.corrected else r.before) or 0 for r in rows if r.judged)
    added = sum(r.added_s for r in rows)
    out = {
        "layers": _int(s.get("layers"), len(rows)),
        "inspected": _int(s.get("inspected"), inspected),
        "corrected_layers": _int(s.get("corrected_layers"), corrected),
        "defects_found": _int(s.get("defects_detected"), sum(r.before or 0 for r in rows)),
        "defects_remaining": _int(s.get("defects_remaining"), remaining),
        "escalated": _int(s.get("escalated_layers"), sum(1 for r in rows if r.escalated)),
        "not_judged": _int(s.get("not_judged"), sum(1 for r in rows if not r.judged and not r.skipped)),
        "skipped": sum(1 for r in rows if r.skipped),
        "passes": _int(s.get("passes"), sum(r.passes for r in rows)),
        "added_time_s": _num(s.get("added_time_s"), added),
        "time_overhead_pct": _num(s.get("time_overhead_pct")),
        "time_open_loop_s": _num(s.get("time_open_loop_s"), _num(s.get("print_time_s"))),
        "time_closed_loop_s": _num(s.get("time_closed_loop_s")),
    }
    if out["time_overhead_pct"] is None and out["time_open_loop_s"]:
        out["time_overhead_pct"] = 100.0 * out["added_time_s"] / out["time_open_loop_s"]
    return out


# ---------------------------------------------------------------- formatting
def esc(v: Any) -> str:
    return html.escape(str(v), quote=True)


def fmt_duration(s: float | None) -> str:
    if s is None:
        return "not recorded"
    s = float(s)
    if s < 60:
        return f"{s:.1f} s"
    m, sec = divmod(int(round(s)), 60)
    if m < 60:
        return f"{m} min {sec:02d} s"
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min"


def _pct(a: float | None, b: float | None) -> str:
    if a is None or not b:
        return ""
    return f"{100.0 * a / b:.1f} %"


def _nice_step(span: float, target: int = 6) -> float:
    if span <= 0:
        return 1.0
    raw = span / target
    mag = 10 ** math.floor(math.log10(raw))
    for m in (1, 2, 2.5, 5, 10):
        if raw <= m * mag:
            return m * mag
    return 10 * mag


def _ticks(lo: float, hi: float, target: int = 6) -> list[float]:
    step = _nice_step(hi - lo, target)
    start = math.ceil(lo / step - 1e-9) * step
    out, v = [], start
    while v <= hi + 1e-9:
        out.append(round(v, 10))
        v += step
    return out


def _tick_label(v: float) -> str:
    return f"{v:g}" if abs(v - round(v)) > 1e-9 else str(int(round(v)))


# ---------------------------------------------------------------- charts
def svg_defects_plot(rows: list[LayerRow], threshold: float | None, title_id: str = "plot-title",
                     series: Sequence[tuple[str, str, Sequence[float | None]]] | None = None,
                     aria: str = "Defects per layer, before and after correction, against layer height",
                     ticks_for_later: bool = False, mark_ironed: bool = True) -> str:
    """Bars of defects per layer against Z: one series per (label, colour, values).

    Default series: found at the first inspection (BEFORE) and left after correction (AFTER),
    the second drawn narrower on top. With `ticks_for_later`, later series are short
    horizontal marks at their value instead (two counts of the same thing, compared)."""
    W, H, L, R, T, B = 960, 340, 56, 16, 20, 52
    pw, ph = W - L - R, H - T - B
    zs = [r.z if r.z is not None else float(r.index) for r in rows]
    if series is None:
        series = (("found at first inspection", BEFORE, [r.before for r in rows]),
                  ("left after correction", AFTER, [r.after if r.corrected else None for r in rows]))
    vals = [v for _, _, s in series for v in s if v is not None]
    ymax = max([1.0] + vals + ([threshold] if threshold else []))
    yticks = _ticks(0, ymax * 1.05, 5)
    ymax = max(ymax, yticks[-1])
    if zs:
        zlo, zhi = min(zs), max(zs)
    else:
        zlo, zhi = 0.0, 1.0
    pitch = min((b - a for a, b in zip(sorted(zs), sorted(zs)[1:]) if b > a), default=1.0)
    zlo, zhi = zlo - pitch / 2, zhi + pitch / 2
    sx = lambda z: L + (z - zlo) / (zhi - zlo) * pw  # noqa: E731
    sy = lambda v: T + ph - v / ymax * ph  # noqa: E731
    bw = max(1.0, min(24.0, pitch / (zhi - zlo) * pw * 0.9))
    parts = [f'<svg class="chart" viewBox="0 0 {W} {H}" role="img" aria-labelledby="{title_id}" '
             f'xmlns="http://www.w3.org/2000/svg"><title id="{title_id}">{esc(aria)}</title>',
             f'<rect x="{L}" y="{T}" width="{pw}" height="{ph}" fill="#ffffff" stroke="#dee2e6"/>']
    for v in yticks:
        y = sy(v)
        parts.append(f'<line x1="{L}" x2="{L + pw}" y1="{y:.1f}" y2="{y:.1f}" stroke="#e9ecef"/>'
                     f'<text x="{L - 6}" y="{y + 4:.1f}" text-anchor="end" class="tick">{_tick_label(v)}</text>')
    for z in _ticks(zlo + pitch / 2, zhi - pitch / 2, 10) if zs else []:
        x = sx(z)
        parts.append(f'<line x1="{x:.1f}" x2="{x:.1f}" y1="{T + ph}" y2="{T + ph + 5}" stroke="#868e96"/>'
                     f'<text x="{x:.1f}" y="{T + ph + 18}" text-anchor="middle" class="tick">{_tick_label(z)}</text>')
    for k, (label, colour, values) in enumerate(series):
        w = bw * (1.0 if k == 0 else 0.55 ** k)   # later series narrower, drawn on top
        tick = ticks_for_later and k > 0
        if tick:
            w = max(bw + 2.0, 6.0)
        first = series[0][2]
        for i, (z, v, r) in enumerate(zip(zs, values, rows)):
            # a mark at 0 only where it says something: the first series had defects there
            if v is None or (v <= 0 and not (tick and first[i])):
                continue
            y = sy(v)
            top, height = (y - 1.5, 3.0) if tick else (y, T + ph - y)
            parts.append(f'<rect class="{"mark" if tick else "bar"}" x="{sx(z) - w / 2:.2f}" y="{top:.2f}" width="{w:.2f}" height="{height:.2f}" '
                         f'fill="{colour}"><title>layer {r.index} (Z {_tick_label(z)} mm): {v:g} {esc(label)}</title></rect>')
    ironed = mark_ironed and any(r.corrected for r in rows)
    for z, r in zip(zs, rows):
        if ironed and r.corrected:   # ironed layers: a blue mark just under the axis (also when nothing was left)
            parts.append(f'<rect class="ironed" x="{sx(z) - max(1.5, bw / 2):.2f}" y="{T + ph + 1}" width="{max(3.0, bw):.2f}" height="4" '
                         f'fill="{AFTER}"><title>layer {r.index}: ironed {r.passes}x</title></rect>')
        if not r.judged and not r.skipped:   # a layer with no verdict: a grey mark under the axis
            parts.append(f'<rect class="nj" x="{sx(z) - 1.5:.2f}" y="{T + ph + 24}" width="3" height="6" fill="#adb5bd">'
                         f'<title>layer {r.index}: not judged {esc(r.error)}</title></rect>')
    if threshold:
        y = sy(threshold)
        parts.append(f'<line x1="{L}" x2="{L + pw}" y1="{y:.1f}" y2="{y:.1f}" stroke="{THRESHOLD}" '
                     f'stroke-dasharray="6 4" stroke-width="1.5"/>'
                     f'<text x="{L + pw - 4}" y="{y - 5:.1f}" text-anchor="end" class="tick halo">threshold {threshold:g}</text>')
    parts.append(f'<text x="{L + pw / 2}" y="{H - 8}" text-anchor="middle" class="axis">layer height Z (mm)</text>'
                 f'<text x="14" y="{T + ph / 2}" text-anchor="middle" class="axis" '
                 f'transform="rotate(-90 14 {T + ph / 2})">defects in the layer</text></svg>')
    legend = "".join(f'<li><span class="swatch" style="background:{c}"></span>{esc(lbl)}</li>' for lbl, c, _ in series)
    if ironed:
        legend += f'<li><span class="swatch" style="background:{AFTER};height:4px;vertical-align:3px"></span>ironed (mark under the axis)</li>'
    if threshold:
        legend += '<li><span class="swatch dash"></span>decision threshold</li>'
    if any(not r.judged and not r.skipped for r in rows):
        legend += '<li><span class="swatch" style="background:#adb5bd"></span>not judged (no verdict)</li>'
    return "".join(parts) + f'<ul class="legend">{legend}</ul>'


def _bbox_of(arrays: Iterable[np.ndarray]) -> tuple[float, float, float, float] | None:
    arrs = [a for a in arrays if len(a)]
    if not arrs:
        return None
    allp = np.vstack(arrs)
    return float(allp[:, 0].min()), float(allp[:, 1].min()), float(allp[:, 0].max()), float(allp[:, 1].max())


def svg_heatmap(outline: list[np.ndarray], outline_note: str, found: list[dict], left: list[dict],
                title_id: str = "heat-title") -> str:
    """Where the defects were, over the part's outline in bed XY (Y up, like the bed seen from above)."""
    pts_found = np.array([[d["x_mm"], d["y_mm"]] for d in found], float).reshape(-1, 2)
    pts_left = np.array([[d["x_mm"], d["y_mm"]] for d in left], float).reshape(-1, 2)
    box = _bbox_of(outline + [pts_found, pts_left])
    if box is None:
        return '<p class="empty">No outline and no located defects were recorded.</p>'
    x0, y0, x1, y1 = box
    span = max(x1 - x0, y1 - y0, 5.0)
    pad = 0.06 * span
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half_w, half_h = max(x1 - x0, 5.0) / 2 + pad, max(y1 - y0, 5.0) / 2 + pad
    x0, x1, y0, y1 = cx - half_w, cx + half_w, cy - half_h, cy + half_h
    L, T, R, B = 48, 12, 12, 40
    pw = 560.0
    ph = pw * (y1 - y0) / (x1 - x0)
    if ph > 640:
        pw, ph = pw * 640 / ph, 640.0
    W, H = L + pw + R + 90, T + ph + B
    sx = lambda x: L + (x - x0) / (x1 - x0) * pw  # noqa: E731
    sy = lambda y: T + ph - (y - y0) / (y1 - y0) * ph  # noqa: E731
    parts = [f'<svg class="chart heat" viewBox="0 0 {W:.0f} {H:.0f}" role="img" aria-labelledby="{title_id}" '
             f'xmlns="http://www.w3.org/2000/svg"><title id="{title_id}">Defect locations in bed X-Y over the part outline '
             f'({len(found)} found, {len(left)} left)</title>',
             f'<rect x="{L}" y="{T}" width="{pw:.1f}" height="{ph:.1f}" fill="#f8f9fa" stroke="#dee2e6"/>']
    # Density: a grid of about 2 mm cells (at most 48 across).
    cell = max(2.0, (x1 - x0) / 48)
    nx, ny = max(1, int(math.ceil((x1 - x0) / cell))), max(1, int(math.ceil((y1 - y0) / cell)))
    peak = 0
    if len(pts_found):
        hist, _, _ = np.histogram2d(pts_found[:, 0], pts_found[:, 1], bins=[nx, ny],
                                    range=[[x0, x0 + nx * cell], [y0, y0 + ny * cell]])
        peak = int(hist.max())
        for i, j in zip(*np.nonzero(hist)):
            c = int(hist[i, j])
            shade = HEAT[min(len(HEAT) - 1, 1 + int((len(HEAT) - 2) * (c - 1) / max(1, peak - 1)))] if peak > 1 else HEAT[3]
            xa, ya = sx(x0 + i * cell), sy(y0 + (j + 1) * cell)
            parts.append(f'<rect x="{xa:.1f}" y="{ya:.1f}" width="{cell / (x1 - x0) * pw:.1f}" '
                         f'height="{cell / (y1 - y0) * ph:.1f}" fill="{shade}"><title>{c} defect(s) near X '
                         f'{x0 + (i + 0.5) * cell:.0f}, Y {y0 + (j + 0.5) * cell:.0f} mm</title></rect>')
    for lp in outline:
        d = "M" + " L".join(f"{sx(x):.1f},{sy(y):.1f}" for x, y in lp) + " Z"
        parts.append(f'<path d="{d}" fill="none" stroke="{OUTLINE}" stroke-width="1.2"/>')
    for x, y in pts_left:
        parts.append(f'<circle cx="{sx(x):.1f}" cy="{sy(y):.1f}" r="3.5" fill="{AFTER}" stroke="#ffffff" stroke-width="1">'
                     f'<title>left after correction at X {x:.1f}, Y {y:.1f} mm</title></circle>')
    for v in _ticks(x0, x1, 6):
        parts.append(f'<text x="{sx(v):.1f}" y="{T + ph + 16:.1f}" text-anchor="middle" class="tick">{_tick_label(v)}</text>')
    for v in _ticks(y0, y1, 6):
        parts.append(f'<text x="{L - 6}" y="{sy(v) + 4:.1f}" text-anchor="end" class="tick">{_tick_label(v)}</text>')
    parts.append(f'<text x="{L + pw / 2:.1f}" y="{H - 6:.1f}" text-anchor="middle" class="axis">bed X (mm)</text>'
                 f'<text x="12" y="{T + ph / 2:.1f}" text-anchor="middle" class="axis" '
                 f'transform="rotate(-90 12 {T + ph / 2:.1f})">bed Y (mm)</text>')
    # Colour key.
    kx = L + pw + 20
    for k, shade in enumerate(HEAT[1:]):
        parts.append(f'<rect x="{kx:.1f}" y="{T + 14 + k * 18}" width="16" height="16" fill="{shade}"/>')
    parts.append(f'<text x="{kx + 22:.1f}" y="{T + 26}" class="tick">1</text>'
                 f'<text x="{kx + 22:.1f}" y="{T + 14 + (len(HEAT) - 2) * 18 + 12}" class="tick">{max(peak, 1)}</text>'
                 f'<text x="{kx:.1f}" y="{T + 6}" class="tick">per cell</text></svg>')
    note = (f'<p class="note">Cells of {cell:.0f} mm, shaded by how many defects were found there at the first '
            f'inspection over all layers; blue dots: defects left in the part (not ironed, or not sealed by ironing). Outline: {esc(outline_note)}.</p>')
    return "".join(parts) + note


def svg_time_bar(totals: dict[str, float], title_id: str = "time-title") -> str:
    total = sum(totals.values())
    if total <= 0:
        return '<p class="empty">No step durations were recorded.</p>'
    W, H = 960, 56
    parts = [f'<svg class="chart" viewBox="0 0 {W} {H}" role="img" aria-labelledby="{title_id}" '
             f'xmlns="http://www.w3.org/2000/svg"><title id="{title_id}">Where the added time went: '
             + esc(", ".join(f"{k} {fmt_duration(v)}" for k, v in totals.items())) + "</title>"]
    x = 0.0
    for k, v in totals.items():
        w = v / total * W
        parts.append(f'<rect x="{x:.1f}" y="8" width="{w:.1f}" height="40" fill="{STEP_COLOURS.get(k, STEP_COLOURS["other"])}">'
                     f'<title>{esc(k)}: {fmt_duration(v)} ({100 * v / total:.1f} %)</title></rect>')
        if w > 70:
            parts.append(f'<text x="{x + w / 2:.1f}" y="33" text-anchor="middle" class="barlabel">{esc(k)}</text>')
        x += w
    return "".join(parts) + "</svg>"


# ---------------------------------------------------------------- outline and thumbnails
PACKAGE_DATA = Path(__file__).resolve().parent.parent / "data"


def _gcode_path(rep: dict, report_dir: Path) -> Path | None:
    """The G-code the print ran, when it can still be found: as recorded, beside the report,
    or (for the demo's files) among the bundled bellows slices."""
    s = rep.get("settings") if isinstance(rep.get("settings"), dict) else {}
    cands = [c for c in (rep.get("gcode"), s.get("gcode"), rep.get("file"), s.get("file")) if isinstance(c, str) and c]
    for cand in cands:
        p = Path(os.path.expanduser(cand))
        for q in ([p] if p.is_absolute() else [report_dir / p, Path.cwd() / p]) + [report_dir / p.name]:
            if q.is_file():
                return q
    for cand in cands:
        name = Path(cand).name
        for q in (PACKAGE_DATA / name, PACKAGE_DATA / f"{name}.gz"):
            if name and q.is_file() and q.suffix in (".gz", ".gcode"):
                return q
    return None


def load_print_file(path: Path):
    """The layer index of a G-code file (the G-code core's indexer), or None when unusable."""
    try:
        from ..gcode.index import index_bytes, index_file
    except ImportError:
        return None
    try:
        if str(path).endswith(".gz"):   # the bundled demo files (read into memory, never changed)
            import gzip

            with gzip.open(path, "rb") as fh:
                return index_bytes(fh.read(), str(path))
        return index_file(str(path))
    except (ClpError, OSError, EOFError):
        return None


def part_outline(rep: dict, rows: list[LayerRow], report_dir: Path) -> tuple[list[np.ndarray], str]:
    """The part's outline in bed XY: recorded loops, else the G-code's, else a bounding box."""
    top = _loops_of({"loops": rep.get("outline") or []})
    if top:
        return top, "recorded in report.json"
    with_loops = [r for r in rows if r.loops]
    if with_loops:
        return _widest(r.loops for r in with_loops), "the layers' external perimeters recorded in report.json"
    gpath = _gcode_path(rep, report_dir)
    pf = load_print_file(gpath) if gpath else None
    if pf is not None and getattr(pf, "layers", None):
        wanted = {r.index for r in rows}
        cands = [[np.asarray(lp.points, float) for lp in lay.loops]
                 for lay in pf.layers if (not wanted or lay.index in wanted) and lay.loops]
        if cands:
            return _widest(cands), f"external perimeters from {gpath.name}"
    boxes = [b for b in (_layer_bbox(lay) for lay in rep.get("layers") or [] if isinstance(lay, dict)) if b]
    if boxes:
        b = (min(x[0] for x in boxes), min(x[1] for x in boxes), max(x[2] for x in boxes), max(x[3] for x in boxes))
        return [np.array([[b[0], b[1]], [b[2], b[1]], [b[2], b[3]], [b[0], b[3]]])], "bounding box of the layers"
    return [], "none recorded (G-code not found): defect positions only"


def _layer_bbox(lay: dict):
    b = lay.get("bbox")
    if isinstance(b, (list, tuple)) and len(b) == 4 and all(_num(v) is not None for v in b):
        return tuple(float(v) for v in b)
    return None


def _widest(layers_loops: Iterable[list[np.ndarray]]) -> list[np.ndarray]:
    """The loops of the layer with the largest footprint (the part's silhouette, roughly)."""
    best, best_area = [], -1.0
    for loops in layers_loops:
        box = _bbox_of(loops)
        if box is None:
            continue
        area = (box[2] - box[0]) * (box[3] - box[1])
        if area > best_area:
            best, best_area = loops, area
    return best


def make_thumbnail(src: Path, dst: Path, width: int = THUMB_WIDTH, marks: Sequence[tuple] = (),
                   annotated: Path | None = None, newer_than: float = 0.0) -> bool:
    """A small JPEG of a frame, with `marks` (u, v, r px in the frame, BGR colour) circled; with
    `annotated`, the full-size frame with the same circles too. Kept when already up to date."""
    import cv2

    try:
        fresh = max(src.stat().st_mtime, newer_than)
        if dst.is_file() and dst.stat().st_mtime >= fresh and (annotated is None or
                                                               (annotated.is_file() and annotated.stat().st_mtime >= fresh)):
            return True
        img = cv2.imread(str(src), cv2.IMREAD_COLOR)
    except OSError:
        return False
    if img is None or img.size == 0:
        return False
    h, w = img.shape[:2]
    scale = min(1.0, width / w)
    small = cv2.resize(img, (max(1, int(round(w * scale))), max(1, int(round(h * scale)))),
                       interpolation=cv2.INTER_AREA) if scale < 1 else img.copy()
    for u, v, r, colour in marks:
        # Thick enough to see on a 160 px thumbnail; the circle sits just outside the defect.
        cv2.circle(small, (int(round(u * scale)), int(round(v * scale))), max(5, int(round(r * scale)) + 3), colour, 2, cv2.LINE_AA)
    if annotated is not None and marks:
        big = img.copy()
        t = max(2, int(round(min(w, h) / 300)))
        for u, v, r, colour in marks:
            cv2.circle(big, (int(round(u)), int(round(v))), int(round(r)) + 4 * t, colour, t, cv2.LINE_AA)
        if not _imwrite(annotated, big, 80):   # the frames' own quality: the folder stays small
            return False
    return _imwrite(dst, small, 80)


def _imwrite(path: Path, img, quality: int) -> bool:
    import cv2

    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_atomic(path, buf.tobytes())
    return True


def load_calibration(rep: dict, report_dir: Path, override: str | None = None):
    """The camera the print used: --calibration, report.json's, or camera.yaml beside it."""
    from ..errors import CalibrationError
    from ..vision.camera import CameraModel

    if override:
        return CameraModel.from_yaml(override)
    s = rep.get("settings") if isinstance(rep.get("settings"), dict) else {}
    for cand in (rep.get("calibration"), s.get("calibration")):
        if isinstance(cand, dict):
            return CameraModel.from_dict(cand, source="report.json")
        if isinstance(cand, str) and cand:
            p = Path(os.path.expanduser(cand))
            p = p if p.is_absolute() else report_dir / p
            if p.is_file():
                return CameraModel.from_yaml(p)
    for name in ("camera.yaml", "calibration.yaml"):
        if (report_dir / name).is_file():
            return CameraModel.from_yaml(report_dir / name)
    raise CalibrationError(f"{report_dir}: no camera calibration recorded: pass --calibration CAL.yaml "
                           "(the one the print used)")


def _frame_geometry(row: LayerRow, name: str):
    """(inspection pass, nozzle pose, crop offset) of a saved frame, or None when it cannot be placed."""
    cap = row.captures.get(name, {})
    stem_tag = Path(name).stem.rsplit("_", 1)[-1].lower()
    p = _int(cap.get("pass"))
    if p is None:
        p = int(stem_tag[1:]) if stem_tag[:1] == "p" and stem_tag[1:].isdigit() else 0
    pose = _pose_of(cap.get("pose")) or row.pose
    roi = cap.get("roi")
    if ("roi" not in cap and stem_tag != "full") or pose is None or row.z is None:
        return None         # e.g. a crop whose box was not recorded
    off = (roi[0], roi[1]) if isinstance(roi, (list, tuple)) and len(roi) == 4 else (0, 0)
    return p, pose, off


def defect_marks(cam, z: float, pose, off, dets: list[dict], colour: str) -> list[tuple]:
    """Circles (u, v, r px in the saved frame, BGR) around located defects."""
    if cam is None or not dets:
        return []
    xy = np.array([[d["x_mm"], d["y_mm"]] for d in dets], float)
    try:
        px = cam.project_xy(xy, z, pose)
        ppm = cam.px_per_mm(pose, z, at_xy=xy[0])
    except Exception:   # a calibration that cannot project here: no circles, still a thumbnail
        return []
    out = []
    for (u, v), d in zip(px, dets):
        r = math.sqrt(max(d.get("area_mm2") or 0.0, 0.05) / math.pi) * ppm
        if np.isfinite(u) and np.isfinite(v):
            out.append((u - off[0], v - off[1], r, _bgr(colour)))
    return out


def frame_marks(row: LayerRow, name: str, k: int, cam) -> list[tuple]:
    """Where the recorded defects of this frame's inspection are in the frame (px), to circle them."""
    geo = _frame_geometry(row, name) if cam is not None and row.defects else None
    if geo is None or geo[0] >= len(row.defects):
        return []
    p, pose, off = geo
    return defect_marks(cam, row.z, pose, off, row.defects[p], BEFORE if p == 0 else AFTER)


def _bgr(hex_colour: str) -> tuple[int, int, int]:
    return tuple(int(hex_colour[i:i + 2], 16) for i in (5, 3, 1))


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def _frame_label(name: str, k: int) -> str:
    stem = Path(name).stem.lower()
    if stem.endswith("full"):
        return "full frame"
    if stem.endswith("raw") or k == 0:
        return "before"
    tail = stem.rsplit("_", 1)[-1]
    if tail.startswith("p") and tail[1:].isdigit():
        return f"after pass {int(tail[1:])}"
    return f"frame {k + 1}"


def _is_full(name: str) -> bool:
    return Path(name).stem.lower().endswith("_full")


def _frame_files(row: LayerRow, name: str, k: int, report_dir: Path, cam, newer_than: float):
    """(thumbnail, link target) for a frame, or None when the frame file is missing."""
    src = report_dir / name
    if not src.is_file() or report_dir.resolve() not in src.resolve().parents:
        return None
    marks = frame_marks(row, name, k, cam)
    stem = Path(name).stem + ".jpg"
    thumb, ann = Path(THUMBS) / stem, (Path(ANNOTATED) / stem if marks else None)
    ok = make_thumbnail(src, report_dir / thumb, marks=marks, annotated=report_dir / ann if ann else None,
                        newer_than=newer_than)
    if not ok:
        return Path(name).as_posix(), Path(name).as_posix(), 0
    return thumb.as_posix(), (ann or Path(name)).as_posix(), len(marks)


def frames_html(row: LayerRow, report_dir: Path, cam=None, newer_than: float = 0.0) -> str:
    """Thumbnails of a layer's frames (defects circled), each a link to the full-size frame; a
    full camera frame, when saved, is linked from the first inspection's caption."""
    full = [n for n in row.frames if _is_full(n) and (report_dir / n).is_file()]
    full_link = f' · <a href="{esc(Path(full[0]).as_posix())}">full frame</a>' if full else ""
    cells = []
    for k, name in enumerate(n for n in row.frames if not _is_full(n)):
        label = _frame_label(name, k)
        alt = f"Layer {row.index} {label}"
        got = _frame_files(row, name, k, report_dir, cam, newer_than)
        if got is None:
            cells.append(f'<figure class="frame missing"><div class="ph">frame missing</div><figcaption>{esc(label)}</figcaption></figure>')
            continue
        img_src, href, n_marks = got
        circled = f", {n_marks} defect(s) circled" if n_marks else ""
        original = f' · <a href="{esc(Path(name).as_posix())}">original</a>' if href != Path(name).as_posix() else ""
        extra = full_link if label == "before" else ""
        cells.append(f'<figure class="frame"><a href="{esc(href)}" title="open the full-size frame">'
                     f'<img src="{esc(img_src)}" alt="{esc(alt + circled)}" loading="lazy" width="{THUMB_WIDTH}"></a>'
                     f'<figcaption>{esc(label)}{original}{extra}</figcaption></figure>')
    if not cells and full_link:
        cells.append(f'<span class="muted">only the{full_link[2:]}</span>')
    return "".join(cells) or '<span class="muted">no frames saved</span>'


# ---------------------------------------------------------------- page
CSS = """
:root{--fg:#212529;--muted:#5c636a;--line:#dee2e6;--card:#f8f9fa;--ok:#2b8a3e;--warn:#c92a2a}
*{box-sizing:border-box}
body{margin:0;font:16px/1.5 system-ui,-apple-system,"Segoe UI",Roboto,"Noto Sans",sans-serif;color:var(--fg);background:#fff}
main{max-width:1100px;margin:0 auto;padding:24px 20px 48px}
h1{font-size:1.7rem;margin:0 0 4px}h2{font-size:1.25rem;margin:36px 0 8px;border-bottom:1px solid var(--line);padding-bottom:4px}
.sub{color:var(--muted);margin:0 0 16px}
.cards{display:grid;grid-template-columns:repeat(auto-fit,minmax(190px,1fr));gap:12px;margin:16px 0}
.card{background:var(--card);border:1px solid var(--line);border-radius:8px;padding:12px 14px}
.card .k{font-size:.85rem;color:var(--muted)}.card .v{font-size:1.6rem;font-weight:650}.card .d{font-size:.85rem;color:var(--muted)}
.chart{width:100%;height:auto;display:block}.heat{max-width:760px}
.tick{font-size:12px;fill:#495057}.halo{paint-order:stroke;stroke:#fff;stroke-width:3px}.axis{font-size:13px;fill:#212529}.barlabel{font-size:13px;fill:#212529}
.legend{list-style:none;padding:0;margin:6px 0 0;display:flex;flex-wrap:wrap;gap:6px 18px;font-size:.9rem}
.swatch{display:inline-block;width:14px;height:14px;border-radius:2px;margin-right:6px;vertical-align:-2px}
.swatch.dash{background:repeating-linear-gradient(90deg,#495057 0 6px,transparent 6px 10px);height:3px;vertical-align:3px}
table{border-collapse:collapse;width:100%;font-size:.92rem}th,td{text-align:left;padding:6px 8px;border-bottom:1px solid var(--line);vertical-align:top}
th{background:var(--card);font-weight:600}td.num,th.num{text-align:right;font-variant-numeric:tabular-nums}
.frames{display:flex;flex-wrap:wrap;gap:8px}.scroll{overflow-x:auto}
.frame{margin:0}.frame img{display:block;width:160px;height:auto;border:1px solid var(--line);border-radius:4px;background:#000}
.frame a:focus-visible img{outline:3px solid #1c7ed6;outline-offset:2px}
.frame figcaption{font-size:.8rem;color:var(--muted)}
.ph{width:160px;height:90px;display:flex;align-items:center;justify-content:center;background:var(--card);border:1px dashed var(--line);color:var(--muted);font-size:.8rem}
.tag{display:inline-block;font-size:.78rem;padding:1px 7px;border-radius:10px;border:1px solid currentColor;margin:0 4px 2px 0}
.tag.fix{color:#1864ab}.tag.esc{color:var(--warn)}.tag.nj{color:#5c636a}.tag.ok{color:var(--ok)}.tag.chg{color:#9c36b5}
.note,.muted,.empty{color:var(--muted);font-size:.9rem}
details{margin-top:12px}summary{cursor:pointer;font-weight:600}
dl.settings{display:grid;grid-template-columns:max-content 1fr;gap:2px 16px;font-size:.9rem}dl.settings dt{color:var(--muted)}dl.settings dd{margin:0;word-break:break-word}
a{color:#1864ab}
.banner{background:#fff4e6;border:1px solid #ffc078;border-radius:6px;padding:8px 12px;margin:8px 0}
@media print{.frames img{width:120px}}
"""


def _card(label: str, value: str, detail: str = "") -> str:
    return (f'<div class="card"><div class="k">{esc(label)}</div><div class="v">{esc(value)}</div>'
            + (f'<div class="d">{esc(detail)}</div>' if detail else "") + "</div>")


def decision_threshold(rep: dict) -> float | None:
    s = rep.get("settings") if isinstance(rep.get("settings"), dict) else {}
    pol = s.get("policy") if isinstance(s.get("policy"), dict) else {}
    for src in (pol, s):
        for k in ("threshold", "decision_threshold", "defect_threshold", "min_defects"):
            v = _num(src.get(k))
            if v is not None:
                return v
    return None


def _tags(r: LayerRow) -> str:
    t = []
    if r.skipped:
        t.append(f'<span class="tag nj">skipped: {esc(r.skipped)}</span>')
    elif not r.judged:
        t.append('<span class="tag nj">not judged</span>')
    if r.corrected:
        t.append(f'<span class="tag fix">corrected ×{r.passes}</span>' if r.passes else '<span class="tag fix">corrected</span>')
    if r.escalated:
        t.append('<span class="tag esc">escalated</span>')
    if r.judged and not r.corrected and r.would_correct:
        t.append('<span class="tag chg">over threshold, not ironed</span>')
    elif r.judged and not r.corrected and not r.escalated:
        t.append('<span class="tag ok">clean</span>' if not r.before else '<span class="tag ok">below threshold</span>')
    return "".join(t)


def _layer_table(rows: list[LayerRow], report_dir: Path, with_frames: bool, cam=None, newer_than: float = 0.0) -> str:
    head = ('<div class="scroll"><table><thead><tr><th scope="col">Layer</th><th scope="col" class="num">Z (mm)</th>'
            '<th scope="col" class="num">Found</th><th scope="col" class="num">Left</th><th scope="col">Outcome</th>'
            '<th scope="col" class="num">Added</th>' + ('<th scope="col">Frames</th>' if with_frames else "")
            + "</tr></thead><tbody>")
    body = []
    for r in rows:
        left = r.after if r.corrected else r.before
        body.append(
            f'<tr id="layer-{r.index}"><th scope="row">{r.index}</th><td class="num">{"" if r.z is None else f"{r.z:.2f}"}</td>'
            f'<td class="num">{"–" if r.before is None else r.before}</td><td class="num">{"–" if left is None else left}</td>'
            f'<td>{_tags(r)}{(" <span class=muted>" + esc(r.error) + "</span>") if r.error else ""}</td>'
            f'<td class="num">{fmt_duration(r.added_s) if r.added_s else "–"}</td>'
            + (f'<td><div class="frames">{frames_html(r, report_dir, cam, newer_than)}</div></td>' if with_frames else "") + "</tr>")
    return head + "".join(body) + "</tbody></table></div>"


def _settings_html(rep: dict) -> str:
    s = rep.get("settings") if isinstance(rep.get("settings"), dict) else {}
    if not s:
        return '<p class="empty">No settings were recorded.</p>'
    items = []

    def walk(prefix: str, v: Any) -> None:
        if isinstance(v, dict) and v:
            for k, sub in v.items():
                walk(f"{prefix}.{k}" if prefix else str(k), sub)
        else:
            items.append(f"<dt>{esc(prefix)}</dt><dd>{esc(json.dumps(v) if not isinstance(v, str) else v)}</dd>")

    walk("", s)
    return f'<dl class="settings">{"".join(items[:200])}</dl>'


def _page(title: str, body: str) -> str:
    return ('<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            '<meta name="viewport" content="width=device-width, initial-scale=1">'
            "<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; img-src 'self' data:; style-src 'unsafe-inline'\">"
            f"<title>{esc(title)}</title><style>{CSS}</style></head><body><main>{body}</main></body></html>\n")


def time_totals(rows: list[LayerRow]) -> dict[str, float]:
    totals = {k: 0.0 for k in STEPS}
    for r in rows:
        for k, v in r.durations.items():
            key = k if k in STEP_COLOURS else "other"
            totals[key] = totals.get(key, 0.0) + v
    return {k: v for k, v in totals.items() if v > 0}


def _summary_cards(s: dict) -> str:
    n = s["layers"] or 0
    overhead = s["time_overhead_pct"]
    verdicts = ", ".join(x for x in (f'{s["not_judged"]} without a verdict' if s["not_judged"] else "",
                                     f'{s["skipped"]} skipped' if s["skipped"] else "") if x)
    return "".join([
        _card("Layers corrected", f'{s["corrected_layers"]} of {n}', _pct(s["corrected_layers"], n) + " of the layers"),
        _card("Defects left", str(s["defects_remaining"]), f'of {s["defects_found"]} found at first inspection'),
        _card("Time added", f"+{overhead:.1f} %" if overhead is not None else fmt_duration(s["added_time_s"]),
              (fmt_duration(s["added_time_s"]) + " " if overhead is not None else "") + "for inspection and correction"),
        _card("Layers inspected", f'{s["inspected"]} of {n}', verdicts or "every layer judged"),
        _card("Ironing passes", str(s["passes"]), f'{s["escalated"]} layer(s) escalated' if s["escalated"] else "no layer escalated"),
    ])


def _time_section(rows: list[LayerRow], s: dict) -> str:
    """Added time, print time with and without the loop, and the per-step breakdown."""
    overhead = s["time_overhead_pct"]
    totals = time_totals(rows)
    total_t = sum(totals.values())
    # Averages: ironing over the layers that were ironed, every other step over the layers it ran on.
    ran = {k: sum(1 for r in rows if r.durations.get(k, 0) > 0) for k in totals}
    per = {"correct": "per corrected layer"}
    trows = "".join(f'<tr><th scope="row"><span class="swatch" style="background:{STEP_COLOURS.get(k, "#ced4da")}"></span>{esc(k)}</th>'
                    f'<td class="num">{fmt_duration(v)}</td><td class="num">{100 * v / total_t:.1f} %</td>'
                    f'<td class="num">{fmt_duration(v / max(1, ran.get(k) or 1))} <span class="muted">{per.get(k, "per layer")}</span></td></tr>'
                    for k, v in totals.items()) if total_t else ""
    table = ('<table><thead><tr><th scope="col">Step</th><th scope="col" class="num">Total</th>'
             '<th scope="col" class="num">Share</th><th scope="col" class="num">Average</th></tr></thead>'
             f"<tbody>{trows}</tbody></table>") if trows else ""
    open_s, closed_s = s["time_open_loop_s"], s["time_closed_loop_s"]
    if open_s and not closed_s:
        closed_s = open_s + (s["added_time_s"] or 0.0)
    both = (f'<p>Print time without the loop {fmt_duration(open_s)}, with it {fmt_duration(closed_s)}.</p>'
            if open_s and closed_s else "")
    return (f'<p>Added: <strong>{fmt_duration(s["added_time_s"])}</strong>'
            + (f' (+{overhead:.1f} % of the print)' if overhead is not None else "") + "</p>"
            + both + f'<figure id="time-bar" style="margin:0">{svg_time_bar(totals)}</figure>{table}')


def _subtitle(rep: dict, thr: float | None) -> str:
    """When, with what, and banners for a print that has not finished or was handed over."""
    settings = rep.get("settings") if isinstance(rep.get("settings"), dict) else {}
    mode = settings.get("mode")
    sub = " · ".join(x for x in (f"started {rep['started']}" if rep.get("started") else "",
                                 f"preset {settings['preset']}" if settings.get("preset") else "",
                                 f"mode {mode}" if mode else "",
                                 f"decision threshold {thr:g} defects" if thr is not None else "",
                                 "shadow: inspected only, nothing corrected" if settings.get("shadow") else "") if x)
    status = ""
    if "finished" in rep and not rep.get("finished"):
        status = ('<p class="banner">This print has not finished (or stopped early): the report shows the layers '
                  'recorded so far. Run <code>clp report</code> again to refresh it.</p>')
    summ = rep.get("summary") if isinstance(rep.get("summary"), dict) else {}
    if summ.get("handed_to_user"):
        status += ('<p class="banner">Defects remained after the last ironing pass and the print was handed to you '
                   '(your PAUSE): nothing resumed it automatically.</p>')
    return f'<p class="sub">{esc(sub)}</p>{status}'


def render_report(rep: dict, report_dir: Path) -> str:
    rows = layer_rows(rep)
    s = summary_of(rep, rows)
    name = Path(str(rep.get("file") or "print")).name
    thr = decision_threshold(rep)
    cards = _summary_cards(s)
    outline, note = part_outline(rep, rows, report_dir)
    found = [d for r in rows for d in (r.defects[0] if r.defects else [])]
    left = [d for r in rows for d in remaining_defects(r)]
    flagged = [r for r in rows if r.corrected or r.would_correct or r.escalated or (not r.judged and not r.skipped) or (r.before or 0) > 0]
    try:
        cam = load_calibration(rep, report_dir)
    except ClpError:
        cam = None          # thumbnails without circles
    try:
        stamp = (report_dir / REPORT_JSON).stat().st_mtime
    except OSError:
        stamp = 0.0
    body = (
        f'<header><h1>Print report: {esc(name)}</h1>{_subtitle(rep, thr)}</header>'
        f'<section aria-labelledby="h-summary"><h2 id="h-summary">Summary</h2><div class="cards">{cards}</div></section>'
        f'<section aria-labelledby="h-plot"><h2 id="h-plot">Defects per layer</h2>'
        f'<p class="note">Dark regions inside the layer\'s outline counted at each layer\'s first photo (orange) and what '
        f'was left after ironing (blue). A layer at or over the threshold is ironed.</p>'
        f'<figure id="defects-plot" style="margin:0">{svg_defects_plot(rows, thr)}</figure></section>'
        f'<section aria-labelledby="h-heat"><h2 id="h-heat">Where the defects were</h2>'
        f'<figure id="heatmap" style="margin:0">{svg_heatmap(outline, note, found, left)}</figure></section>'
        f'<section aria-labelledby="h-time"><h2 id="h-time">Time cost</h2>{_time_section(rows, s)}</section>'
        f'<section aria-labelledby="h-layers"><h2 id="h-layers">Layers with defects</h2>'
        + (_layer_table(flagged, report_dir, True, cam, stamp) if flagged else '<p class="empty">No layer showed a defect.</p>')
        + f'<details><summary>All {len(rows)} layers</summary>{_layer_table(rows, report_dir, True, cam, stamp)}</details></section>'
        f'<section aria-labelledby="h-settings"><h2 id="h-settings">Settings</h2>{_settings_html(rep)}</section>'
        f'<footer><p class="muted">Written by clp-klipper from {REPORT_JSON}. Rebuild with <code>clp report {esc(report_dir.name)}</code>; '
        f'try other detection settings on these frames with <code>clp replay {esc(report_dir.name)}</code>.</p></footer>'
    )
    return _page(f"Print report: {name}", body)


def write_report_html(report_dir: str | os.PathLike) -> Path:
    """(Re)build report.html in the report folder; returns its path."""
    d = Path(report_dir)
    rep = load_report(d)
    page = render_report(rep, d)
    out = d / REPORT_HTML
    _write_atomic(out, page.encode("utf-8"))
    return out


# ---------------------------------------------------------------- the replay page
REPLAY = "#7048e8"
LOST = "#0c8599"
REPLAY_THUMBS = "replay"


def render_replay(res: dict, report_dir: Path) -> str:
    """replay.html: what other settings would have changed on this print's frames."""
    s = res.get("summary", {})
    layers = res.get("layers", [])
    rows = [LayerRow(index=l["index"], z=l.get("z"), judged=l["change"] != "not replayable",
                     before=l["recorded"].get("defects"), after=(l.get("replay") or {}).get("defects"),
                     passes=0, corrected=False, escalated=False, frames=l.get("frames", []), durations={},
                     added_s=0.0, defects=[]) for l in layers]
    rs, ns = res.get("recorded_settings", {}), res.get("replay_settings", {})
    series = (("recorded at the first inspection (bars)", BEFORE, [r.before for r in rows]),
              ("judged again with the new settings (marks)", REPLAY, [r.after if r.judged else None for r in rows]))
    cards = "".join([
        _card("Layers corrected", f'{s.get("corrected_recorded", 0)} → {s.get("corrected_replay", 0)}',
              f'{s.get("newly_corrected", 0)} newly, {s.get("no_longer_corrected", 0)} no longer'),
        _card("Defects at first inspection", f'{s.get("defects_recorded", 0)} → {s.get("defects_replay", 0)}',
              f'{s.get("defects_found", 0)} found, {s.get("defects_lost", 0)} lost'),
        _card("Layers replayed", f'{s.get("replayed", 0)} of {s.get("layers", 0)}',
              f'{s.get("not_replayable", 0)} without a frame to judge' if s.get("not_replayable") else "every layer"),
        _card("Baseline", f'{s.get("baseline_agrees", 0)} of {s.get("replayed", 0)}',
              "layers whose recorded count the saved frames reproduce with the recorded settings"),
    ])
    keys = sorted(set(rs.get("detect", {})) | set(ns.get("detect", {})))
    srows = [("decision threshold (defects)", rs.get("threshold"), ns.get("threshold"))]
    srows += [(f"detect.{k}", rs.get("detect", {}).get(k, "default"), ns.get("detect", {}).get(k, "default")) for k in keys]
    if ns.get("profile") != rs.get("profile"):
        srows.append(("profile", rs.get("profile") or "none", ns.get("profile") or "none"))
    chg = ' <span class="tag chg">changed</span>'
    settings = ('<table><thead><tr><th scope="col">Setting</th><th scope="col">Recorded</th><th scope="col">Replayed</th></tr></thead><tbody>'
                + "".join(f'<tr><th scope="row">{esc(k)}</th><td>{esc(a)}</td><td>{esc(b)}{chg if a != b else ""}</td></tr>'
                          for k, a, b in srows)
                + "</tbody></table>")
    changed = [(l, r) for l, r in zip(layers, rows) if l["change"] in ("newly corrected", "no longer corrected")
               or l.get("found") or l.get("lost")]
    body_rows = []
    try:
        rep = load_report(report_dir)
        by_index = {r.index: r for r in layer_rows(rep)}
        cam = load_calibration(rep, report_dir)
    except (ClpError, OSError):
        by_index, cam = {}, None
    for l, r in changed:
        rp = l.get("replay") or {}
        tag = {"newly corrected": '<span class="tag fix">newly corrected</span>',
               "no longer corrected": '<span class="tag ok">no longer corrected</span>'}.get(
            l["change"], '<span class="tag nj">decision unchanged</span>')
        if l.get("from_recording"):
            tag += '<span class="tag nj">from the recording</span>'
        frames = _replay_frame_html(by_index.get(r.index), l, report_dir, cam)
        body_rows.append(
            f'<tr><th scope="row">{r.index}</th><td class="num">{"" if r.z is None else f"{r.z:.2f}"}</td>'
            f'<td class="num">{esc(l["recorded"].get("defects"))}</td><td class="num">{esc((l.get("baseline") or {}).get("defects"))}</td>'
            f'<td class="num">{esc(rp.get("defects"))}</td>'
            f'<td class="num">{len(l.get("found", []))}</td><td class="num">{len(l.get("lost", []))}</td>'
            f'<td>{tag} <span class="muted">{esc(l.get("note", ""))}</span></td>'
            f'<td><div class="frames">{frames}</div></td></tr>')
    table = ('<div class="scroll"><table><thead><tr><th scope="col">Layer</th><th scope="col" class="num">Z (mm)</th>'
             '<th scope="col" class="num">Recorded</th><th scope="col" class="num">Baseline</th><th scope="col" class="num">Replayed</th>'
             '<th scope="col" class="num">Found</th><th scope="col" class="num">Lost</th><th scope="col">Decision</th>'
             '<th scope="col">First photo</th></tr></thead><tbody>' + "".join(body_rows) + "</tbody></table></div>"
             ) if body_rows else '<p class="empty">No layer changes with these settings.</p>'
    missing = [l for l in layers if l["change"] == "not replayable"]
    miss = ("<details><summary>" + f"{len(missing)} layer(s) could not be replayed</summary><ul>"
            + "".join(f'<li>layer {l["index"]}: {esc(l.get("note", ""))}</li>' for l in missing[:500]) + "</ul></details>") if missing else ""
    name = Path(str(res.get("file") or "print")).name
    thr = ns.get("threshold")
    body = (
        f'<header><h1>Replay: {esc(name)}</h1><p class="sub">The frames this print saved, judged again with other '
        f'settings. Nothing was printed. <a href="{REPORT_HTML}">The print\'s report</a>.</p></header>'
        f'<section aria-labelledby="h-summary"><h2 id="h-summary">What would change</h2><div class="cards">{cards}</div></section>'
        f'<section aria-labelledby="h-settings"><h2 id="h-settings">Settings</h2>{settings}</section>'
        f'<section aria-labelledby="h-plot"><h2 id="h-plot">Defects per layer</h2>'
        f'<figure id="defects-plot" style="margin:0">{svg_defects_plot(rows, thr, series=series, ticks_for_later=True, mark_ironed=False, aria="Defects per layer as recorded and as judged again, against layer height")}</figure></section>'
        f'<section aria-labelledby="h-layers"><h2 id="h-layers">Layers that change</h2>{table}{miss}</section>'
        f'<footer><p class="muted">Written by <code>clp replay</code>. Photos: purple circles, the defects the new settings '
        f'find; teal, defects the print found that they miss. Baseline: the saved frame judged with the print\'s own '
        f'settings (the frames are JPEG files, not the live images). Found: defects the new settings see that the print did not; '
        f'lost: defects the print saw that the new settings miss (matched within 1 mm).</p></footer>')
    return _page(f"Replay: {name}", body)


def _replay_frame_html(row: LayerRow | None, layer: dict, report_dir: Path, cam) -> str:
    """The first inspection's photo with what the replay saw circled (purple) and what it
    lost (teal); a new thumbnail every replay (the settings differ each time)."""
    if row is None:
        return '<span class="muted">no frame</span>'
    crops = [f for f in row.frames if Path(f).stem.lower().endswith("_raw")] or [f for f in row.frames if _is_full(f)]
    if not crops or not (report_dir / crops[0]).is_file():
        return '<span class="muted">no frame</span>'
    name = crops[0]
    geo = _frame_geometry(row, name) if cam is not None else None
    marks = []
    if geo is not None:
        _, pose, off = geo
        seen = (layer.get("replay") or {}).get("located") or []
        marks = defect_marks(cam, row.z, pose, off, seen, REPLAY) + defect_marks(cam, row.z, pose, off, layer.get("lost") or [], LOST)
    stem = Path(name).stem + ".jpg"
    thumb, ann = Path(REPLAY_THUMBS) / stem, Path(REPLAY_THUMBS) / ("full_" + stem)
    ok = make_thumbnail(report_dir / name, report_dir / thumb, marks=marks, annotated=report_dir / ann if marks else None,
                        newer_than=float("inf"))
    src = thumb.as_posix() if ok else Path(name).as_posix()
    href = ann.as_posix() if ok and marks else Path(name).as_posix()
    n_seen = len((layer.get("replay") or {}).get("located") or [])
    alt = f"Layer {row.index} first photo, {n_seen} defect(s) seen by the replay circled, {len(layer.get('lost') or [])} lost"
    return (f'<figure class="frame"><a href="{esc(href)}" title="open the full-size frame"><img src="{esc(src)}" '
            f'alt="{esc(alt)}" loading="lazy" width="{THUMB_WIDTH}"></a><figcaption>replayed · '
            f'<a href="{esc(Path(name).as_posix())}">original</a></figcaption></figure>')


def write_replay_html(report_dir: str | os.PathLike, result: dict) -> Path:
    d = Path(report_dir)
    out = d / REPLAY_HTML
    _write_atomic(out, render_replay(result, d).encode("utf-8"))
    return out
