"""`clp report DIR`: (re)build a print's report page, report.html, from its report.json.

DIR may also be a folder of report folders (what `clp demo --report DIR` writes):
each one's page is rebuilt."""
from __future__ import annotations

from pathlib import Path

from ..report import REPORT_JSON, write_report_html

NAME = "report"
HELP = "(re)build report.html in a print's report folder (from its report.json and frames)"


def add_arguments(p) -> None:
    p.add_argument("dir", metavar="DIR", help="the report folder a print wrote (holds report.json), or a folder of them")


def report_folders(d: Path) -> list[Path]:
    """DIR itself when it holds report.json, else its subfolders that do (sorted)."""
    if (d / REPORT_JSON).is_file() or not d.is_dir():
        return [d]
    subs = sorted(p for p in d.iterdir() if p.is_dir() and (p / REPORT_JSON).is_file())
    return subs or [d]


def run(args) -> int:
    for d in report_folders(Path(args.dir)):
        print(write_report_html(d))
    return 0
