"""A whole G-code file over a MarlinLink, line by line, with no layer loop (the calibration target).

For files that need no inspection: the lines go in order, comments stripped; a
firmware `Error:` during the print fails it (PrinterError), so nothing that
follows (a capture tour) runs on a print that went wrong.
"""
from __future__ import annotations

from ...errors import PrinterError
from .protocol import MarlinLink, clean


def gcode_lines(text: str) -> list[str]:
    """The commands of a G-code text, comments and blank lines dropped."""
    return [c for c in (clean(ln) for ln in text.splitlines()) if c]


def print_lines(link: MarlinLink, lines: list[str], name: str, timeout: float = 4 * 3600.0) -> None:
    """Run `lines` and return once the firmware has acknowledged the last one."""
    link.run(lines, timeout=timeout, name=name)
    if link.errors:
        raise PrinterError(f"the printer reported errors while printing {name}: {link.errors[0]}")
