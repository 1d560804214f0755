"""The report's sections on how each layer was judged: the outline registration and its drift,
the thin gaps (length x width, apart from round holes), the tally the decision weighed, and
the normal look learned from the print's clean layers.

Each section reads what report.json has (control/controller.py writes it: per inspection
`registration`, `holes`, `gaps`, `tally`, `normal_look`; in the summary `registration` and
`normal_look`) and says plainly when an older report has none of it.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from .charts import svg_drift
from .common import GAP, esc, lenient_float, lenient_int
from .reading import LayerRow

# A correction that wanders further than this from the first layer's is worth a look at the mount.
DRIFT_WARN_MM = 0.2


def _detect_setting(rep: dict, key: str) -> float:
    """A detection setting as the print ran it: report.json's settings.detect, else the default."""
    s = rep.get("settings") if isinstance(rep.get("settings"), dict) else {}
    det = s.get("detect") if isinstance(s.get("detect"), dict) else {}
    v = lenient_float(det.get(key))
    if v is not None:
        return v
    from ..vision.detect import DetectSettings
    return float(getattr(DetectSettings(), key))


def ranges(nums: list[int]) -> str:
    """1, 2, 3, 7, 9, 10 -> "1-3, 7, 9-10"."""
    out, run = [], []
    for n in sorted(set(nums)):
        if run and n == run[-1] + 1:
            run.append(n)
            continue
        if run:
            out.append(f"{run[0]}–{run[-1]}" if len(run) > 1 else str(run[0]))
        run = [n]
    if run:
        out.append(f"{run[0]}–{run[-1]}" if len(run) > 1 else str(run[0]))
    return ", ".join(out)


# ---------------------------------------------------------------- per-layer cells
def registration_cell(r: LayerRow) -> str:
    g = r.registration
    if g is None:
        return '<span class="muted">–</span>'
    bits = []
    if g["dx_mm"] is not None and g["dy_mm"] is not None:
        bits.append(f'dx {g["dx_mm"]:+.2f} dy {g["dy_mm"]:+.2f} mm')
    if g["deg"] is not None:
        bits.append(f'{g["deg"]:+.2f}°')
    if g["scale"] is not None:
        bits.append(f'×{g["scale"]:.3f}')
    fit = f'fit {g["fit"]:.2f}' if g["fit"] is not None else ""
    if not g["ok"]:
        return (f'<span class="tag nj">poor fit</span> {esc(fit)}'
                + (f' <span class="muted">{esc(g["note"])}</span>' if g["note"] else ""))
    return esc(" ".join(bits)) + (f' <span class="muted">{esc(fit)}</span>' if fit else "")


def tally_cell(r: LayerRow, threshold: float | None) -> str:
    """holes + gap weights = tally, against the threshold (the numbers of the first inspection)."""
    if not r.judged or r.before is None:
        return "–"
    tally = r.tally if r.tally is not None else r.before
    first_gaps = r.gaps[0] if r.gaps else []
    gw = r.grooves or {}
    under = int(lenient_int(gw.get("weight")) or 0) if gw.get("flagged") else 0
    if r.holes is None:
        text = str(tally)
    else:
        w = sum(g["weight"] or 0 for g in first_gaps)
        text = f"{r.holes} + {w}" if first_gaps or under else str(tally)
        if under:
            text += f" + {under} = {tally}"
        elif first_gaps:
            text += f" = {tally}"
    over = threshold is not None and tally >= threshold
    mark = (f' <span class="muted">{"≥" if over else "<"} {threshold:g}</span>' if threshold is not None else "")
    note = (f' <span class="tag">under-extruded: grooves {float(gw.get("depth") or 0):.2f} darker than the lines</span>'
            if under else "")
    title = "round holes + gap weights + the grooves' weight = tally" if under else "round holes + gap weights = tally"
    return f'<span title="{esc(title)}">{esc(text)}</span>{mark}{note}'


def gaps_cell(r: LayerRow) -> str:
    first = r.gaps[0] if r.gaps else []
    if not first:
        return "–" if r.holes is None else "0"
    items = ", ".join(f'{g["length_mm"]:.1f} × {g["width_mm"]:.2f}' for g in first[:4])
    more = f" +{len(first) - 4}" if len(first) > 4 else ""
    return f'{len(first)} <span class="muted">({esc(items)}{more} mm)</span>'


# ---------------------------------------------------------------- sections
def _registration_stats(rep: dict, rows: list[LayerRow]) -> dict[str, Any]:
    """The print's registration figures: report.json's summary where present, else from the layers."""
    summ = rep.get("summary") if isinstance(rep.get("summary"), dict) else {}
    s = summ.get("registration") if isinstance(summ.get("registration"), dict) else {}
    regs = [(r.index, r.registration) for r in rows if r.registration]
    ok = [(i, g) for i, g in regs if g["ok"] and g["dx_mm"] is not None and g["dy_mm"] is not None]
    out: dict[str, Any] = {"layers": lenient_int(s.get("layers"), len(regs)),
                           "poor_fits": lenient_int(s.get("poor_fits"), len(regs) - len(ok))}
    if ok:
        xy = np.array([[g["dx_mm"], g["dy_mm"]] for _, g in ok], float)
        d = np.hypot(*(xy - xy[0]).T)
        out.update(max_shift_mm=float(np.hypot(*xy.T).max()), drift_mm=float(d.max()), drift_layer=int(ok[int(np.argmax(d))][0]),
                   max_turn_deg=max(abs(g["deg"] or 0.0) for _, g in ok),
                   scales=(min(g["scale"] or 1.0 for _, g in ok), max(g["scale"] or 1.0 for _, g in ok)))
    for k in ("max_shift_mm", "drift_mm", "max_turn_deg"):
        v = lenient_float(s.get(k))
        if v is not None:
            out[k] = v
    if lenient_int(s.get("drift_layer")) is not None:
        out["drift_layer"] = lenient_int(s.get("drift_layer"))
    return out


def _refused(rows: list[LayerRow]) -> list[int]:
    """Layers not judged because their outline did not register (detect.py says so in the error)."""
    return [r.index for r in rows if not r.judged and "outline not registered" in r.error]


def registration_section(rep: dict, rows: list[LayerRow]) -> str:
    regs = [(r.index, r.registration) for r in rows if r.registration]
    refused = _refused(rows)
    said = (f'<p id="not-registered"><strong>{len(refused)} layer(s) not judged</strong> because the outline did not '
            f'fit the photo (layers {esc(ranges(refused))}): misregistration is never counted as defects.</p>'
            if refused else "")
    if not regs:
        return said + ('<p class="empty">No outline registration was recorded (an older report, or registration '
                       'was off): the outline was used where the calibration projected it.</p>')
    st = _registration_stats(rep, rows)
    parts = [f'<p>{st["layers"]} layer(s) registered: before counting, the layer\'s outline was moved onto the '
             'edges seen in the photo (shift, turn and scale within a bounded search), so a calibration a little off '
             'is not counted as defects.']
    if "max_shift_mm" in st:
        parts.append(f' Largest correction {st["max_shift_mm"]:.2f} mm, largest turn {st["max_turn_deg"]:.2f}°'
                     + (f', scale {st["scales"][0]:.3f}–{st["scales"][1]:.3f}' if "scales" in st else "") + ".")
    if st["poor_fits"]:
        parts.append(f' <strong>{st["poor_fits"]} poor fit(s)</strong>: the outline did not match the photo\'s edges '
                     'there, so the correction was not applied.')
    parts.append("</p>" + said)
    drift = st.get("drift_mm")
    if drift is not None:
        where = (f' (furthest at layer {st["drift_layer"]})'
                 if st.get("drift_layer") is not None and drift >= 0.005 else "")
        if drift >= DRIFT_WARN_MM:
            parts.append(f'<p class="banner" id="drift-warning">The correction drifted {drift:.2f} mm from the first '
                         f'layer\'s{where}: a camera mount that slips shows like this. Check the mount and recalibrate '
                         '(<code>clp calibrate</code>).</p>')
        else:
            parts.append(f'<p>Drift across layers: {drift:.2f} mm from the first layer\'s correction{where}; '
                         f'steady (under {DRIFT_WARN_MM:g} mm).</p>')
    parts.append(f'<figure id="drift-chart" style="margin:0">{svg_drift(regs)}</figure>')
    parts.append('<p class="note">A steady offset is the calibration\'s own error, taken back at every layer; a line '
                 'that climbs or jumps is the camera moving on the head. Per-layer numbers are in the layer table.</p>')
    return "".join(parts)


def _match(g: dict, after: list[dict]) -> dict | None:
    """The gap of a later inspection that is this one (its centre near), or None."""
    if g["x_mm"] is None:
        return None
    best, best_d = None, max(1.0, g["length_mm"] / 2)
    for h in after:
        if h["x_mm"] is None:
            continue
        d = math.hypot(h["x_mm"] - g["x_mm"], h["y_mm"] - g["y_mm"])
        if d <= best_d:
            best, best_d = h, d
    return best


def gaps_section(rep: dict, rows: list[LayerRow]) -> str:
    looked = any(r.holes is not None or r.gaps for r in rows)
    found = [(r, g) for r in rows for g in (r.gaps[0] if r.gaps else [])]
    holes = sum(r.holes or 0 for r in rows if r.judged)
    unit = _detect_setting(rep, "gap_unit_mm")
    if not found:
        if not looked:
            return ('<p class="empty">No thin gaps were recorded (an older report, or a detection mode that does not '
                    'look for them).</p>')
        return f'<p>No thin gap was found; {holes} round hole(s) at the first inspections.</p>'
    total = sum(g["length_mm"] for _, g in found)
    longest = max(g["length_mm"] for _, g in found)
    head = (f'<p>{len(found)} thin gap(s) along the lines on {len({r.index for r, _ in found})} layer(s), '
            f'{total:.1f} mm in all, the longest {longest:.1f} mm; and {holes} round hole(s), counted apart. '
            f'A gap is a leak path along the toolpath: in the decision it weighs ⌈length / {unit:g} mm⌉ '
            f'(a 5 mm gap counts {math.ceil(5 / unit) if unit > 0 else 1}), not one.</p>')

    def row(r: LayerRow, g: dict) -> str:
        if r.corrected and len(r.gaps) > 1:
            m = _match(g, r.gaps[-1])
            after = ("sealed" if m is None else f'still seen: {m["length_mm"]:.1f} × {m["width_mm"]:.2f} mm')
        else:
            after = "not ironed"
        pos = f'{g["x_mm"]:.1f}, {g["y_mm"]:.1f}' if g["x_mm"] is not None and g["y_mm"] is not None else "–"
        ang = f'{g["angle_deg"]:.0f}°' if g["angle_deg"] is not None else "–"
        return (f'<tr><td data-label="Layer"><a href="#layer-{r.index}">{r.index}</a></td>'
                f'<td class="num" data-label="Length × width">{g["length_mm"]:.2f} × {g["width_mm"]:.2f} mm</td>'
                f'<td class="num wide-only" data-label="Direction">{ang}</td>'
                f'<td class="num" data-label="Weight">{"–" if g["weight"] is None else g["weight"]}</td>'
                f'<td class="num wide-only" data-label="X, Y (mm)">{pos}</td><td data-label="After correction">{esc(after)}</td></tr>')

    def table(items) -> str:
        return ('<table class="gaps"><thead><tr><th scope="col">Layer</th><th scope="col" class="num">Length × width</th>'
                '<th scope="col" class="num wide-only">Direction</th><th scope="col" class="num">Weight</th>'
                '<th scope="col" class="num wide-only">X, Y (mm)</th>'
                f'<th scope="col">After correction</th></tr></thead><tbody>{"".join(row(r, g) for r, g in items)}</tbody></table>')

    by_layer = sorted(found, key=lambda t: (t[0].index, -t[1]["length_mm"]))
    if len(found) > 12:     # the longest shown, every gap folded
        top = sorted(found, key=lambda t: -t[1]["length_mm"])[:8]
        tables = (f'<p>The 8 longest:</p>{table(top)}'
                  f'<details id="all-gaps"><summary>All {len(found)} gaps, by layer</summary>{table(by_layer)}</details>')
    else:
        tables = table(by_layer)
    key = (f'<p class="note"><span class="swatch" style="background:{GAP}"></span>The heatmap above draws each gap as a '
           'stroke of its length and direction.</p>')
    return head + key + tables


def tally_note(rep: dict, rows: list[LayerRow], threshold: float | None) -> str:
    """How the decision counts, said once above the layer table."""
    unit = _detect_setting(rep, "gap_unit_mm")
    any_gaps = any(r.gaps and r.gaps[0] for r in rows)
    thr = f"{threshold:g}" if threshold is not None else "the threshold"
    return (f'<p class="note">The decision: a layer is ironed when its <strong>tally</strong> reaches {thr}. The tally '
            f'is the round holes plus each thin gap\'s weight (⌈length / {unit:g} mm⌉)'
            + ('' if any_gaps else ', here only round holes') + '; <em>Found</em> and <em>Left</em> are tallies at '
            'the first and the last inspection.</p>')


def look_section(rep: dict, rows: list[LayerRow]) -> str:
    summ = rep.get("summary") if isinstance(rep.get("summary"), dict) else {}
    look = summ.get("normal_look") if isinstance(summ.get("normal_look"), dict) else None
    per = [(r.index, r.look) for r in rows if r.look]
    if look is None and not per:
        return ('<p class="empty">No normal look was recorded (fixed-threshold detection, or an older report): each '
                'layer was judged on its own.</p>')
    look = look or {}
    src = [lenient_int(v) for v in look.get("from_layers") or [] if lenient_int(v) is not None]
    n = lenient_int(look.get("layers"), len(src)) or 0
    tail, texture = lenient_float(look.get("tail")), lenient_float(look.get("texture"))
    used = [i for i, lk in per if lk.get("learned")]
    parts = ['<p>The controller learns what a clean layer of this print looks like (this filament, light and camera) '
             'from the first layers judged clean, and judges the layers after with it instead of each layer\'s own, '
             'noisier estimate.</p>']
    if look.get("ready") and tail is not None:
        gap, contrast, max_contrast = (_detect_setting(rep, k) for k in ("auto_gap", "auto_contrast", "auto_max_contrast"))
        cut = max(min(tail - gap, 1 - contrast), 1 - max_contrast)
        parts.append('<dl class="settings" id="look-figures">'
                     f'<dt>learned from</dt><dd>{n} clean layer(s): {esc(ranges(src)) if src else "not recorded"}</dd>'
                     f'<dt>darkest clean texture (tail)</dt><dd>{tail:.3f} of the normal look</dd>'
                     + (f'<dt>texture spread</dt><dd>{texture:.4f}</dd>' if texture is not None else "")
                     + f'<dt>cut-off</dt><dd>a pixel darker than {cut:.3f} of its local normal look is a defect pixel '
                     f'(tail − {gap:g}, at most 1 − {contrast:g}, never below 1 − {max_contrast:g})</dd>'
                     f'<dt>judged with it</dt><dd>{len(used)} layer(s)'
                     + (f': {esc(ranges(used))}' if used else "") + '</dd></dl>')
    else:
        parts.append(f'<p>Not learned: {n} clean layer(s) seen'
                     + (f' ({esc(ranges(src))})' if src else "")
                     + ', fewer than it needs; every layer was judged on its own look.</p>')
    tails = [(i, lenient_float(lk.get("layer_tail", lk.get("tail")))) for i, lk in per]
    tails = [(i, t) for i, t in tails if t is not None]
    if tails:
        lo, hi = min(t for _, t in tails), max(t for _, t in tails)
        parts.append(f'<p class="note">Each layer\'s own estimate of the tail ranged {lo:.3f}–{hi:.3f} over {len(tails)} '
                     'layer(s): the spread the learned value takes out.</p>')
    return "".join(parts)
