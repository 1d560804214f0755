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
from .common import REPORT_HTML, REPORT_JSON, STEP_COLOURS, _pct, esc, fmt_duration, write_atomic
from .frames import frames_html
from .reading import (LayerRow, decision_threshold, layer_rows, load_report, remaining_defects, summary_of,
                      time_totals)
from .sources import load_calibration, part_outline


def _asset(name: str) -> str:
    return resources.files(__package__).joinpath(name).read_text(encoding="utf-8")


CSS = _asset("style.css")
PAGE = Template(_asset("page.html"))
REPORT_BODY = Template(_asset("report_body.html"))


def page(title: str, body: str) -> str:
    return PAGE.substitute(title=esc(title), css=CSS, body=body)


def _card(label: str, value: str, detail: str = "") -> str:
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
    body = REPORT_BODY.substitute(
        name=esc(name), subtitle=_subtitle(rep, thr), cards=cards, defects_plot=svg_defects_plot(rows, thr),
        heatmap=svg_heatmap(outline, note, found, left), time=_time_section(rows, s),
        flagged=(_layer_table(flagged, report_dir, True, cam, stamp) if flagged
                 else '<p class="empty">No layer showed a defect.</p>'),
        n_layers=len(rows), all_layers=_layer_table(rows, report_dir, True, cam, stamp), settings=_settings_html(rep),
        report_json=REPORT_JSON, dir=esc(report_dir.name))
    return page(f"Print report: {name}", body)


def write_report_html(report_dir: str | os.PathLike) -> Path:
    """(Re)build report.html in the report folder; returns its path."""
    d = Path(report_dir)
    rep = load_report(d)
    text = render_report(rep, d)
    out = d / REPORT_HTML
    write_atomic(out, text.encode("utf-8"))
    return out
