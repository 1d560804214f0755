"""index.html of a folder of report folders (what `clp demo` writes): the figures table and a
link to each report. Same frame and style as the report page; links stay relative, so the
folder can be copied or served under any prefix.
"""
from __future__ import annotations

import os
from pathlib import Path

from .common import REPORT_HTML, REPORT_JSON, esc, write_atomic
from .page import page

INDEX_HTML = "index.html"

# The words every view of the demo uses (CLI table, this index, each report page).
LEFT_IN_PART = "Defects left in the part"
LEFT_IN_PART_NOTE = ("the simulation's truth: defects it made that no ironing sealed, each hole or gap one "
                     "(only a simulation knows it)")
CAMERA = "Camera tallies: found → still seen"
CAMERA_NOTE = ("what the camera counted at each layer's first photo and at its last photo after ironing, "
               "summed over the layers (a thin gap weighs ceil(length / gap_unit_mm), 2 mm by default, as in the "
               "decision); the report pages' \"found at first inspection\" and \"still seen after correction\"")


def _pct(v) -> str:
    return "–" if v is None else f"{float(v):.1f} %"


def render_index(table: dict, title: str = "clp demo", intro: str = "", footer: str = "") -> str:
    """`table`: setting -> figures (hosts.simdemo.figures), with "report" the folder of each."""
    rows = []
    for name, t in table.items():
        rel = f"{esc(name)}/{REPORT_HTML}"
        open_n, closed_n = t.get("defects_open"), t.get("defects_closed")
        red = t.get("defects_reduction_pct")
        found, seen = t.get("camera_found"), t.get("camera_still_seen")
        cam = f"{found} → {seen}" if found is not None and seen is not None else "–"
        rows.append(
            f'<tr><th scope="row" data-label="Setting"><a href="{rel}">{esc(name)}</a></th>'
            f'<td class="num" data-label="Layers">{esc(t.get("layers", "–"))}</td>'
            f'<td class="num" data-label="Left in the part">{open_n} → {closed_n}'
            + (f' <span class="muted">(−{red:.1f} %)</span>' if red is not None else "") + "</td>"
            f'<td class="num" data-label="Camera: found → still seen">{cam}</td>'
            f'<td class="num" data-label="Layers corrected">{_pct(t.get("corrected_layers_pct"))}</td>'
            f'<td class="num" data-label="Time added">{_pct(t.get("time_added_pct"))}</td>'
            f'<td class="num" data-label="Inspection / layer">'
            + ("–" if t.get("inspection_s_per_layer") is None else f'{t["inspection_s_per_layer"]:.2f} s') + "</td>"
            f'<td data-label="Report"><a href="{rel}">report</a> · <a href="{esc(name)}/{REPORT_JSON}">json</a></td></tr>')
    table_html = (
        '<div class="scroll"><table class="cards-narrow demo" id="demo-table"><thead><tr><th scope="col">Setting</th>'
        '<th scope="col" class="num">Layers</th>'
        f'<th scope="col" class="num">{esc(LEFT_IN_PART)} (open loop → closed loop)</th>'
        f'<th scope="col" class="num">{esc(CAMERA)} (closed loop)</th>'
        '<th scope="col" class="num">Layers corrected</th><th scope="col" class="num">Time added</th>'
        '<th scope="col" class="num">Inspection / layer</th><th scope="col">Report</th></tr></thead>'
        f'<tbody>{"".join(rows)}</tbody></table></div>')
    notes = (f'<p class="note" id="words-truth"><strong>{esc(LEFT_IN_PART)}</strong>: {esc(LEFT_IN_PART_NOTE)}.</p>'
             f'<p class="note" id="words-camera"><strong>{esc(CAMERA)}</strong>: {esc(CAMERA_NOTE)}.</p>')
    body = (f'<header><h1>{esc(title)}</h1>{intro}</header>'
            f'<section aria-labelledby="h-results"><h2 id="h-results">Results</h2>{table_html}{notes}</section>'
            f'<footer>{footer}</footer>')
    return page(title, body)


def write_index(folder: str | os.PathLike, table: dict, **kw) -> Path:
    """Write index.html into `folder` (atomically); returns its path."""
    out = Path(folder) / INDEX_HTML
    write_atomic(out, render_index(table, **kw).encode("utf-8"))
    return out
