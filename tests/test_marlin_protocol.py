"""Marlin host protocol: the pure parts (checksums, line format, replies as real firmwares print them)."""
import pytest

from clp_klipper.errors import PrinterError
from clp_klipper.hosts.marlin.protocol import checksum, clean, format_line, parse_position, parse_reply, parse_temps


def test_checksum_and_line_format_match_marlin():
    # RepRap wiki example: "N123 M105*36"... computed: XOR of every byte before '*'
    body = "N0 M110 N0"
    cs = 0
    for c in body.encode():
        cs ^= c
    assert checksum(body) == cs
    assert format_line(7, "G1 X10 Y20") == f"N7 G1 X10 Y20*{checksum('N7 G1 X10 Y20')}\n".encode()


def test_line_too_long_is_a_clear_error():
    with pytest.raises(PrinterError, match="too long"):
        format_line(1, "M117 " + "x" * 120)


def test_clean_strips_comments_and_blanks():
    assert clean("G1 X1 Y2 ; move\n") == "G1 X1 Y2"
    assert clean(";TYPE:External perimeter\n") == ""
    assert clean("   \n") == ""


@pytest.mark.parametrize("text,kind,line", [
    ("ok", "ok", None),
    ("ok T:210.0 /210.0 B:60.0 /60.0 T0:210.0 /210.0 @:0 B@:0", "ok", None),
    ("Resend: 42", "resend", 42),
    ("Resend:42", "resend", 42),
    ("rs N42", "resend", 42),
    ("rs N:42", "resend", 42),
    ("echo:busy: processing", "busy", None),
    ("busy: processing", "busy", None),
    ("wait", "wait", None),
    ("start", "start", None),
    ("Error:checksum mismatch, Last Line: 41", "lineerror", None),
    ("Error:Line Number is not Last Line Number+1, Last Line: 41", "lineerror", None),
    ("Error:No Checksum with line number, Last Line: 41", "lineerror", None),
    ("Error:Printer halted. kill() called!", "fatal", None),
    ("Error:Printer stopped due to errors. Fix the error and use M999 to restart.", "fatal", None),
    ("Error: THERMAL RUNAWAY", "fatal", None),
    ("!! Printer halted. kill() called!", "fatal", None),
    ("Error:Heater decoupled", "error", None),
    (" T:150.00 /210.00 B:60.00 /60.00 @:127 B@:0 W:?", "temp", None),
    ("T:210.0 E:0 W:?", "temp", None),
    ("echo:Unknown command: \"X\"", "echo", None),
    ("X:10.00 Y:20.00 Z:0.30 E:1.20 Count X:10.00 Y:20.00 Z:0.30", "other", None),
])
def test_replies_as_firmwares_print_them(text, kind, line):
    r = parse_reply(text)
    assert r.kind == kind
    assert r.line == line


def test_temperatures_parsed_from_ok_and_wait_forms():
    t = parse_temps("ok T:210.0 /215.0 B:60.5 /60.0 T0:210.0 /215.0 @:0 B@:0")
    assert t["T"] == (210.0, 215.0) and t["B"] == (60.5, 60.0) and t["T0"] == (210.0, 215.0)
    t = parse_temps("T:150.3 E:0 W:?")          # Prusa-Firmware's M109 progress
    assert t == {"T": (150.3, None)}
    assert parse_reply("ok T:20.0 /0.0 B:21.0 /0.0 @:0 B@:0").temps["B"] == (21.0, 0.0)


def test_position_reply():
    assert parse_position("X:10.00 Y:20.00 Z:0.30 E:1.20 Count X:10.00 Y:20.00 Z:0.30") == (10.0, 20.0, 0.3, 1.2)
    assert parse_position("ok") is None
