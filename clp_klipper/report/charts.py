"""The report's charts as inline SVG: defects per layer against Z, the defect heatmap, the time bar.

Axis ticks come from `ticks`, which is safe for every range a print can give (one layer,
equal values, zero, NaN, huge): it always returns a short, finite list.
"""
from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np

from .common import AFTER, BEFORE, DX, DY, GAP, HEAT, OUTLINE, STEP_COLOURS, THRESHOLD, esc, fmt_duration
from .reading import LayerRow

MAX_TICKS = 60


def _nice_step(span: float, target: int = 6) -> float:
    """A 1-2-2.5-5 step giving about `target` intervals over `span` (> 0, finite)."""
    if not span > 0 or not math.isfinite(span):
        return 1.0
    raw = span / target
    mag = 10 ** math.floor(math.log10(raw))
    for m in (1, 2, 2.5, 5, 10):
        if raw <= m * mag:
            return m * mag
    return 10 * mag


def ticks(lo: float, hi: float, target: int = 6) -> list[float]:
    """Axis ticks at multiples of a nice step within [lo, hi]: always a short, finite list.

    Degenerate ranges a print gives (one layer, every value equal, a span below the
    floats' resolution at that magnitude) get one tick at the value; NaN or infinite
    ends get none. Ticks are counted by integer multiples, never by adding the step
    (a step below a float's spacing would never move)."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return []
    if hi < lo:
        lo, hi = hi, lo
    span = hi - lo
    if not math.isfinite(span) or span <= max(abs(lo), abs(hi)) * 1e-9 or span == 0:
        return [_round(lo, 1.0)] if math.isfinite(span) else []
    step = _nice_step(span, target)
    k0 = math.ceil(lo / step - 1e-9)
    k1 = math.floor(hi / step + 1e-9)
    if k1 - k0 > MAX_TICKS:          # cannot happen with a nice step; a guard all the same
        k1 = k0 + MAX_TICKS
    return [_round(k * step, step) for k in range(k0, k1 + 1)]


def _round(v: float, step: float) -> float:
    digits = max(10, 3 - math.floor(math.log10(step))) if step > 0 else 10
    return round(v, digits)


_ticks = ticks


def _tick_label(v: float) -> str:
    return f"{v:g}" if abs(v - round(v)) > 1e-9 else str(int(round(v)))


def svg_defects_plot(rows: list[LayerRow], threshold: float | None, title_id: str = "plot-title",
                     series: Sequence[tuple[str, str, Sequence[float | None]]] | None = None,
                     aria: str = "Defects per layer, before and after correction, against layer height",
                     ticks_for_later: bool = False, mark_ironed: bool = True) -> str:
    """Bars of defects per layer against Z: one series per (label, colour, values).

    Default series: found at the first inspection (BEFORE) and still seen after correction (AFTER),
    the second drawn narrower on top. With `ticks_for_later`, later series are short
    horizontal marks at their value instead (two counts of the same thing, compared)."""
    W, H, L, R, T, B = 960, 340, 56, 16, 20, 52
    pw, ph = W - L - R, H - T - B
    zs = [r.z if r.z is not None else float(r.index) for r in rows]
    if series is None:
        series = (("found at first inspection", BEFORE, [r.before for r in rows]),
                  ("still seen after correction", AFTER, [r.after if r.corrected else None for r in rows]))
    vals = [v for _, _, s in series for v in s if v is not None]
    ymax = max([1.0] + vals + ([threshold] if threshold else []))
    yticks = _ticks(0, ymax * 1.05, 5) or [0.0]
    ymax = max(ymax, yticks[-1])
    if zs:
        zlo, zhi = min(zs), max(zs)
    else:
        zlo, zhi = 0.0, 1.0
    pitch = min((b - a for a, b in zip(sorted(zs), sorted(zs)[1:]) if b > a), default=1.0)
    zlo, zhi = zlo - pitch / 2, zhi + pitch / 2
    if not zhi - zlo > 0 or not math.isfinite(zhi - zlo):   # Z so large that half a pitch is lost
        mid = (zlo + zhi) / 2 if math.isfinite(zlo + zhi) else zlo
        half = max(0.5, abs(mid) * 1e-6)
        zlo, zhi, pitch = mid - half, mid + half, half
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


def bbox_of(arrays: Iterable[np.ndarray]) -> tuple[float, float, float, float] | None:
    arrs = [a for a in arrays if len(a)]
    if not arrs:
        return None
    allp = np.vstack(arrs)
    return float(allp[:, 0].min()), float(allp[:, 1].min()), float(allp[:, 0].max()), float(allp[:, 1].max())


def _gap_ends(g: dict) -> np.ndarray | None:
    """The two ends of a gap (its length along its direction, centred on it), or None."""
    if g.get("x_mm") is None or g.get("y_mm") is None:
        return None
    a = math.radians(g.get("angle_deg") or 0.0)
    h = g["length_mm"] / 2
    d = np.array([math.cos(a) * h, math.sin(a) * h])
    c = np.array([g["x_mm"], g["y_mm"]], float)
    return np.array([c - d, c + d])


def svg_heatmap(outline: list[np.ndarray], outline_note: str, found: list[dict], left: list[dict],
                title_id: str = "heat-title", gaps: Sequence[tuple[int, dict]] = ()) -> str:
    """Where the defects were, over the part's outline in bed XY (Y up, like the bed seen from above).

    `gaps`: (layer, gap) of the thin gaps at the first inspection, drawn as strokes of their
    length along their direction (a 5 mm gap looks like one, not like a dot)."""
    found = [d for d in found if d.get("kind") != "gap"] if gaps else found
    strokes = [(i, g, e) for i, g in gaps for e in [_gap_ends(g)] if e is not None]
    pts_found = np.array([[d["x_mm"], d["y_mm"]] for d in found], float).reshape(-1, 2)
    pts_left = np.array([[d["x_mm"], d["y_mm"]] for d in left], float).reshape(-1, 2)
    box = bbox_of(outline + [pts_found, pts_left] + [e for _, _, e in strokes])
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
    for i, g, e in strokes:
        parts.append(f'<line class="gap" x1="{sx(e[0][0]):.1f}" y1="{sy(e[0][1]):.1f}" x2="{sx(e[1][0]):.1f}" y2="{sy(e[1][1]):.1f}" '
                     f'stroke="{GAP}" stroke-width="3" stroke-linecap="round" opacity="0.8"><title>layer {i}: gap '
                     f'{g["length_mm"]:.1f} x {g["width_mm"]:.2f} mm at X {g["x_mm"]:.1f}, Y {g["y_mm"]:.1f}</title></line>')
    for x, y in pts_left:
        parts.append(f'<circle cx="{sx(x):.1f}" cy="{sy(y):.1f}" r="3.5" fill="{AFTER}" stroke="#ffffff" stroke-width="1">'
                     f'<title>still seen after correction at X {x:.1f}, Y {y:.1f} mm</title></circle>')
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
    what = "round holes" if strokes else "defects"
    gap_note = (f'; purple strokes: the {len(strokes)} thin gap(s) found at the first inspection, drawn at their length '
                'and direction' if strokes else "")
    note = (f'<p class="note">Cells of {cell:.0f} mm, shaded by how many {what} were found there at the first '
            f'inspection over all layers{gap_note}; blue dots: defects still seen after correction (not ironed, or not '
            f'sealed by ironing). Outline: {esc(outline_note)}.</p>')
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


def svg_drift(points: Sequence[tuple[float, dict]], title_id: str = "drift-title", max_mm: float | None = None) -> str:
    """The outline registration's correction across the print: dx and dy (mm) per layer, poor
    fits marked. A steady offset is the calibration's; a trend is a camera mount slipping.

    `points`: (layer, registration) with `dx_mm`, `dy_mm`, `ok` (see reading.registration_of)."""
    pts = [(float(i), g) for i, g in points if g.get("dx_mm") is not None and g.get("dy_mm") is not None]
    if not pts:
        return '<p class="empty">No registration was recorded for these layers.</p>'
    W, H, L, R, T, B = 960, 280, 96, 16, 16, 50
    pw, ph = W - L - R, H - T - B
    xs = [i for i, _ in pts]
    vals = [v for _, g in pts for v in (g["dx_mm"], g["dy_mm"])]
    lim = 1.15 * max([0.05, max_mm or 0.0] + [abs(v) for v in vals])
    yticks = _ticks(-lim, lim, 4) or [0.0]
    lim = max(lim, abs(yticks[0]), abs(yticks[-1]))
    xlo, xhi = min(xs), max(xs)
    if xhi - xlo < 1:
        xlo, xhi = xlo - 0.5, xhi + 0.5
    sx = lambda x: L + (x - xlo) / (xhi - xlo) * pw  # noqa: E731
    sy = lambda v: T + ph / 2 - v / lim * ph / 2  # noqa: E731
    parts = [f'<svg class="chart" viewBox="0 0 {W} {H}" role="img" aria-labelledby="{title_id}" '
             f'xmlns="http://www.w3.org/2000/svg"><title id="{title_id}">Outline registration correction per layer: '
             f'X and Y shift in mm over {len(pts)} layers</title>',
             f'<rect x="{L}" y="{T}" width="{pw}" height="{ph}" fill="#ffffff" stroke="#dee2e6"/>']
    for v in yticks:
        y = sy(v)
        parts.append(f'<line x1="{L}" x2="{L + pw}" y1="{y:.1f}" y2="{y:.1f}" stroke="{"#adb5bd" if v == 0 else "#e9ecef"}"/>'
                     f'<text x="{L - 6}" y="{y + 4:.1f}" text-anchor="end" class="tick">{_tick_label(v)}</text>')
    for x in _ticks(min(xs), max(xs), 10):
        parts.append(f'<text x="{sx(x):.1f}" y="{T + ph + 18}" text-anchor="middle" class="tick">{_tick_label(x)}</text>')
    for key, colour, label in (("dx_mm", DX, "X"), ("dy_mm", DY, "Y")):
        line = " ".join(f"{sx(i):.1f},{sy(g[key]):.1f}" for i, g in pts)
        if len(pts) > 1:
            parts.append(f'<polyline class="drift" points="{line}" fill="none" stroke="{colour}" stroke-width="2"/>')
        for i, g in pts:
            parts.append(f'<circle cx="{sx(i):.1f}" cy="{sy(g[key]):.1f}" r="{2.5 if g.get("ok", True) else 5}" '
                         f'fill="{colour if g.get("ok", True) else "#ffffff"}" stroke="{colour}" stroke-width="1.5">'
                         f'<title>layer {_tick_label(i)}: {label} {g[key]:+.3f} mm'
                         f'{"" if g.get("ok", True) else " (poor fit: not applied)"}</title></circle>')
    parts.append(f'<text x="{L + pw / 2}" y="{H - 8}" text-anchor="middle" class="axis">layer</text>'
                 f'<text x="14" y="{T + ph / 2}" text-anchor="middle" class="axis" '
                 f'transform="rotate(-90 14 {T + ph / 2})">correction (mm)</text></svg>')
    legend = (f'<li><span class="swatch" style="background:{DX}"></span>X shift (dx)</li>'
              f'<li><span class="swatch" style="background:{DY}"></span>Y shift (dy)</li>')
    if any(not g.get("ok", True) for _, g in pts):
        legend += f'<li><span class="swatch" style="background:#fff;border:2px solid {DX}"></span>poor fit (open circle)</li>'
    return "".join(parts) + f'<ul class="legend">{legend}</ul>'
