"""The Printer port over Moonraker's HTTP API (hosts/moonraker/http_printer.py): what a user sees
when the address is wrong. The port against a real Moonraker and Klippy (homing, Klipper's own
refusals, a print that owns the toolhead) is in tests/test_calibrate_stack.py; these need no
stack: a closed port and a web server that is not Moonraker are real conditions, no stand-in.
"""
from __future__ import annotations

import asyncio
import http.server
import threading

import pytest

from clp_klipper.cli import main
from clp_klipper.errors import PrinterError
from clp_klipper.hosts.moonraker.http_printer import MoonrakerHttpPrinter
from clp_klipper.ports import Printer
from stack import free_port


def _ask(url: str):
    async def go():
        async with MoonrakerHttpPrinter(url) as p:
            return await p.homed_axes()
    return asyncio.run(go())


def test_is_a_printer_port():
    assert isinstance(MoonrakerHttpPrinter("http://127.0.0.1:7125"), Printer)


def test_nothing_listening_says_check_the_address():
    url = f"http://127.0.0.1:{free_port()}"
    with pytest.raises(PrinterError, match=r"cannot reach Moonraker at .*check the address and port"):
        _ask(url)


class _WebPage(http.server.BaseHTTPRequestHandler):
    def do_GET(self):   # a web UI's port (nginx, a camera), not Moonraker's API
        body = b"<html><body>Mainsail</body></html>"
        self.send_response(200)
        self.send_header("Content-Type", "text/html")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *a):
        pass


def test_a_web_server_that_is_not_moonraker():
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _WebPage)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        with pytest.raises(PrinterError, match=r"not like Moonraker \(no JSON\): check the address and port"):
            _ask(f"http://127.0.0.1:{srv.server_address[1]}")
    finally:
        srv.shutdown()
        srv.server_close()


def test_capture_reports_an_unreachable_moonraker(tmp_path, capsys):
    pf = tmp_path / "poses.json"
    assert main(["calibrate", "extrinsics", "target", "-o", str(tmp_path / "t.gcode"), "--poses", str(pf)]) == 0
    capsys.readouterr()
    url = f"http://127.0.0.1:{free_port()}"
    base = ["calibrate", "extrinsics", "capture", "--poses", str(pf), "--moonraker", url,
            "--camera", "http://127.0.0.1:1/snapshot", "-o", str(tmp_path / "shots")]
    assert main(base) == 1
    assert f"cannot reach Moonraker at {url}" in capsys.readouterr().err
    assert main(base + ["--print", str(tmp_path / "t.gcode")]) == 1
    assert "--print is for Marlin (--serial)" in capsys.readouterr().err
    assert not (tmp_path / "shots").exists()
