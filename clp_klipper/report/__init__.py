"""The print report a person looks at: `report.html` (and `replay.html`) beside a print's `report.json`.

One self-contained page (no JavaScript, no CDN, no network): a summary with the paper's
figures, defects per layer against height, a heatmap of defect locations over the part's
outline in bed XY, thumbnails of the frames (each a link to the full frame), and where the
added time went. Thumbnails are JPEG files in `thumbs/` next to the page.

Rooms:
    common.py    file names, colours, lenient numbers, text formatting, the atomic write
    reading.py   report.json read leniently into LayerRows and the summary figures
    charts.py    the SVG charts and their axis ticks
    sources.py   the G-code (part outline) and camera calibration found beside the report
    frames.py    thumbnails with the defects circled
    page.py      report.html (page.html, report_body.html and style.css are its templates)
    replay.py    replay.html, what `clp replay` found with other settings (replay_body.html)
"""
from __future__ import annotations

from .common import (AFTER, ANNOTATED, BEFORE, LOST, REPLAY, REPLAY_HTML, REPORT_HTML, REPORT_JSON,  # noqa: F401
                     THUMBS, esc, fmt_duration, lenient_float, lenient_int)
from .page import render_report, write_report_html  # noqa: F401
from .reading import LayerRow, layer_rows, load_report, pass_defects, pose_of, summary_of  # noqa: F401
from .replay import render_replay, write_replay_html  # noqa: F401
from .sources import gcode_path, load_calibration, load_print_file  # noqa: F401
