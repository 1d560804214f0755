"""Console lines the component sends as RESPOND when the extra is not there (outside a
hold, no [clp_hold]): Klipper cuts a line at `;` and parses MSG="..." with shlex, so the
text must survive both without losing what the user needs to read (a name in quotes)."""
from __future__ import annotations

import shlex

import pytest

from clp_klipper.hosts.moonraker.printer import console_text


@pytest.mark.parametrize("msg", [
    "Moonraker has no webcam named 'head'",
    'Moonraker has no webcam named "head"',
    "a; b # c",
    "it's one quote",
    "two\nlines\r\nhere",
    "",
])
def test_console_text_survives_respond(msg):
    text = console_text(msg)
    line = f'RESPOND PREFIX="clp:" MSG="{text}"'
    assert ";" not in line.split("RESPOND", 1)[1]
    words = shlex.split(line)                      # what Klipper's RESPOND parses
    assert words[0] == "RESPOND" and words[-1] == f"MSG={text}"
    if "head" in msg:
        assert "'head'" in text                    # the name keeps its quotes
