"""The print report page (report.html): summary cards, charts, the layer tables, settings.

The page is one self-contained file (no JavaScript, no network): `page.html` is its frame
(a `string.Template`), `style.css` is inlined, the charts are inline SVG (`charts`), and
the thumbnails sit in `thumbs/` beside it (`frames`).
"""
from __future__ import annotations

import json
import os
from importlib import resources
from pathlib import Path
from string import Template
from typing import Any

from ..errors import ClpError
from .charts import svg_defects_plot, svg_heatmap, svg_time_bar
from .common import REPORT_HTML, REPORT_JSON, STEP_COLOURS, pct_text, esc, fmt_duration, lenient_int, write_atomic
from .frames import frames_html
from .sections import gaps_cell, gaps_section, look_section, registration_cell, registration_section, tally_cell, tally_note
from .reading import (LayerRow, decision_threshold, layer_rows, load_report, remaining_defects, summary_of,
                      time_totals)
from .sources import load_calibration, part_outline


def asset(name: str) -> str:
    return resources.files(__package__).joinpath(name).read_text(encoding="utf-8")


CSS = asset("style.css")
PAGE = Template(asset("page.html"))
REPORT_BODY = Template(asset("report_body.html"))


def page(title: str, body: str) -> str:
    return PAGE.substitute(title=esc(title), css=CSS, body=body)


def stat_card(label: str, value: str, detail: str = "") -> str:
    return (f'<div class="card"><div class="k">{esc(label)}</div><div class="v">{esc(value)}</div>'
            + (f'<div class="d">{esc(detail)}</div>' if detail else "") + "</div>")


def _tags(r: LayerRow) -> str:
    t = []
    if r.skipped:
        t.append(f'<span class="tag nj">skipped: {esc(r.skipped)}</span>')
    elif not r.judged:
        t.append('<span class="tag nj">not judged</span>')
    if r.corrected:
        modes = "/".join(dict.fromkeys(m for m, _ in r.ironing if m))
        how = f" ({esc(modes)})" if modes else ""
        why = f' title="{esc("; ".join(w for _, w in r.ironing if w))}"' if r.ironing else ""
        t.append(f'<span class="tag fix"{why}>corrected ×{r.passes}{how}</span>' if r.passes else
                 f'<span class="tag fix"{why}>corrected{how}</span>')
        if r.predicted:
            t.append('<span class="tag ok">not re-inspected: the seal rule closes its holes</span>')
    if r.escalated:
        t.append('<span class="tag esc">escalated</span>')
    if r.judged and not r.corrected and r.would_correct:
        t.append('<span class="tag chg">over threshold, not ironed</span>')
    elif r.judged and not r.corrected and not r.escalated:
        t.append('<span class="tag ok">clean</span>' if not r.before else '<span class="tag ok">below threshold</span>')
    return "".join(t)


def _layer_table(rows: list[LayerRow], report_dir: Path, with_frames: bool, cam=None, newer_than: float = 0.0,
                 threshold: float | None = None, with_reg: bool = False, with_gaps: bool = False) -> str:
    """One row per layer; below ~640 px wide each row becomes a card (style.css: .cards-narrow)."""
    cols = ['<th scope="col">Layer</th>', '<th scope="col" class="num">Z (mm)</th>',
            '<th scope="col" class="num" title="round holes + gap weights = tally, against the threshold">Found (tally)</th>',
            '<th scope="col" class="num">Left</th>']
    if with_gaps:
        cols.append('<th scope="col">Thin gaps (length × width)</th>')
    if with_reg:
        cols.append('<th scope="col">Registration</th>')
    cols += ['<th scope="col">Outcome</th>', '<th scope="col" class="num">Added</th>']
    if with_frames:
        cols.append('<th scope="col">Frames</th>')
    body = []
    for r in rows:
        left = r.after if r.corrected else r.before
        cells = [f'<th scope="row" data-label="Layer">{r.index}</th>',
                 f'<td class="num" data-label="Z (mm)">{"" if r.z is None else f"{r.z:.2f}"}</td>',
                 f'<td class="num" data-label="Found (tally)">{tally_cell(r, threshold)}</td>',
                 f'<td class="num" data-label="Left">{"–" if left is None else left}</td>']
        if with_gaps:
            cells.append(f'<td class="small" data-label="Thin gaps">{gaps_cell(r)}</td>')
        if with_reg:
            cells.append(f'<td class="small" data-label="Registration">{registration_cell(r)}</td>')
        cells += [f'<td data-label="Outcome">{_tags(r)}{(" <span class=muted>" + esc(r.error) + "</span>") if r.error else ""}</td>',
                  f'<td class="num" data-label="Added">{fmt_duration(r.added_s) if r.added_s else "–"}</td>']
        if with_frames:
            cells.append(f'<td data-label="Frames"><div class="frames">{frames_html(r, report_dir, cam, newer_than)}</div></td>')
        body.append(f'<tr id="layer-{r.index}"{" class=flagged" if r.flagged else ""}>{"".join(cells)}</tr>')
    return (f'<div class="scroll"><table class="cards-narrow layers"><thead><tr>{"".join(cols)}</tr></thead>'
            f'<tbody>{"".join(body)}</tbody></table></div>')


def _layers_section(rep: dict, rows: list[LayerRow], report_dir: Path, cam, stamp: float, thr: float | None) -> str:
    """The flagged layers first (ironed, over the threshold, escalated, no verdict); the rest folded."""
    flagged = [r for r in rows if r.flagged]
    rest = [r for r in rows if not r.flagged]
    kw = dict(threshold=thr, with_reg=any(r.registration for r in rows),
              with_gaps=any(r.holes is not None or r.gaps for r in rows))
    out = [tally_note(rep, rows, thr)]
    if flagged:
        out.append(f'<p>{len(flagged)} of {len(rows)} layer(s) flagged: ironed, over the threshold, escalated or '
                   'without a verdict.</p>')
        out.append(_layer_table(flagged, report_dir, True, cam, stamp, **kw))
    else:
        out.append('<p class="empty">No layer was flagged: none reached the threshold and every inspected layer had '
                   'a verdict.</p>')
    if rest:
        seen = sum(1 for r in rest if r.before)
        skipped = sum(1 for r in rest if r.skipped)
        what = ", ".join(x for x in (f"{seen} with defects below the threshold" if seen else "",
                                     f"{skipped} skipped" if skipped else "") if x)
        out.append(f'<details id="other-layers"><summary>The other {len(rest)} layer(s)'
                   f'{(" (" + what + ")") if what else ""}</summary>'
                   f'{_layer_table(rest, report_dir, True, cam, stamp, **kw)}</details>')
    return "".join(out)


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


def _truth_cards(rep: dict) -> list[str]:
    """A simulated print knows what is really in the part (report.json `simulation`, written by
    `clp demo`): said beside what the camera saw, under its own name."""
    sim = rep.get("simulation") if isinstance(rep.get("simulation"), dict) else {}
    left = lenient_int(sim.get("defects_left_in_part"))
    if left is None:
        return []
    made = lenient_int(sim.get("defects_injected"))
    opened = lenient_int(sim.get("open_loop_defects_left_in_part"))
    detail = ", ".join(x for x in (f"of the {made} the simulation made" if made is not None else "",
                                   f"{opened} left with the loop off" if opened is not None else "") if x)
    return [stat_card("Defects left in the part", str(left), (detail + " (simulated truth)").strip())]


def _summary_cards(s: dict, rep: dict | None = None) -> str:
    rep = rep or {}
    n = s["layers"] or 0
    overhead = s["time_overhead_pct"]
    verdicts = ", ".join(x for x in (f'{s["not_judged"]} without a verdict' if s["not_judged"] else "",
                                     f'{s["skipped"]} skipped' if s["skipped"] else "") if x)
    return "".join([
        stat_card("Layers corrected", f'{s["corrected_layers"]} of {n}', pct_text(s["corrected_layers"], n) + " of the layers"),
        stat_card("Defects still seen", str(s["defects_remaining"]),
              f'after correction, of {s["defects_found"]} found at first inspection (camera tallies)'),
        *_truth_cards(rep),
        stat_card("Time added", f"+{overhead:.1f} %" if overhead is not None else fmt_duration(s["added_time_s"]),
              (fmt_duration(s["added_time_s"]) + " " if overhead is not None else "") + "for inspection and correction"),
        stat_card("Layers inspected", f'{s["inspected"]} of {n}', verdicts or "every layer judged"),
        stat_card("Ironing passes", str(s["passes"]), f'{s["escalated"]} layer(s) escalated' if s["escalated"] else "no layer escalated"),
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
    cards = _summary_cards(s, rep)
    outline, note = part_outline(rep, rows, report_dir)
    found = [d for r in rows for d in (r.defects[0] if r.defects else [])]
    left = [d for r in rows for d in remaining_defects(r)]
    try:
        cam = load_calibration(rep, report_dir)
    except ClpError:
        cam = None          # thumbnails without circles
    try:
        stamp = (report_dir / REPORT_JSON).stat().st_mtime
    except OSError:
        stamp = 0.0
    body = REPORT_BODY.substitute(
        name=esc(name), subtitle=_subtitle(rep, thr), cards=cards, defects_plot=svg_defects_plot(rows, thr),
        heatmap=svg_heatmap(outline, note, found, left, gaps=[(r.index, g) for r in rows for g in (r.gaps[0] if r.gaps else [])]),
        time=_time_section(rows, s), registration=registration_section(rep, rows), gaps=gaps_section(rep, rows),
        look=look_section(rep, rows), layers=_layers_section(rep, rows, report_dir, cam, stamp, thr),
        settings=_settings_html(rep),
        report_json=REPORT_JSON, dir=esc(report_dir.name),
        index=(' · <a href="../index.html">all the reports of this run</a>'
               if (report_dir.parent / "index.html").is_file() else ""))
    return page(f"Print report: {name}", body)


def write_report_html(report_dir: str | os.PathLike) -> Path:
    """(Re)build report.html in the report folder; returns its path."""
    d = Path(report_dir)
    rep = load_report(d)
    text = render_report(rep, d)
    out = d / REPORT_HTML
    write_atomic(out, text.encode("utf-8"))
    return out
