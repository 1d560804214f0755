"""What every room of the report shares: file names, colours, lenient numbers, text formatting."""
from __future__ import annotations

import html
import math
from pathlib import Path
from typing import Any

from ..gcode.prepare import atomic_write

REPORT_JSON = "report.json"


REPORT_HTML = "report.html"


REPLAY_HTML = "replay.html"


THUMBS = "thumbs"


ANNOTATED = "annotated"


THUMB_WIDTH = 240

# Chart colours (the browser test looks for BEFORE and AFTER in the screenshot).

# Chart colours (the browser test looks for BEFORE and AFTER in the screenshot).
BEFORE = "#e8590c"


AFTER = "#1c7ed6"


THRESHOLD = "#495057"


OUTLINE = "#212529"


STEPS = ("move", "settle", "capture", "detect", "correct")


STEP_COLOURS = {"move": "#74c0fc", "settle": "#a9e34b", "capture": "#ffd43b", "detect": "#b197fc",
                "correct": "#ff8787", "other": "#ced4da"}


HEAT = ("#fff5eb", "#fdd0a2", "#fdae6b", "#fd8d3c", "#e6550d", "#a63603")

REPLAY = "#7048e8"
GAP = "#9c36b5"          # thin gaps along the lines (heatmap strokes, gap table)
DX, DY = "#1c7ed6", "#e8590c"   # registration drift chart: the correction's X and Y
LOST = "#0c8599"
REPLAY_THUMBS = "replay"


def lenient_float(v: Any, default: float | None = None) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return default
    return f if math.isfinite(f) else default


def lenient_int(v: Any, default: int | None = None) -> int | None:
    f = lenient_float(v)
    return default if f is None else int(round(f))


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


def pct_text(a: float | None, b: float | None) -> str:
    if a is None or not b:
        return ""
    return f"{100.0 * a / b:.1f} %"


def write_atomic(path: Path, data: bytes) -> None:
    """The page and thumbnails are replaced whole (the one atomic_write, with fsync)."""
    atomic_write(Path(path), data)
