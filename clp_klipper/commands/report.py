"""`clp report DIR`: (re)build a print's report page, report.html, from its report.json."""
from __future__ import annotations

from ..control.report_html import write_report_html

NAME = "report"
HELP = "(re)build report.html in a print's report folder (from its report.json and frames)"


def add_arguments(p):
    p.add_argument("dir", metavar="DIR", help="the report folder a print wrote (holds report.json)")


def run(args) -> int:
    path = write_report_html(args.dir)
    print(path)
    return 0
