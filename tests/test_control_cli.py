"""`clp simulate` and `clp demo` end to end (real bundled files, real index, renderer, detector)."""
from __future__ import annotations

import json
import os
import subprocess
import sys

from clp_klipper.cli import main

KEYS = {"layers", "inspected", "corrected_layers", "passes", "defects_injected", "defects_detected",
        "defects_remaining", "time_open_loop_s", "time_closed_loop_s", "time_overhead_pct", "inspection_s_per_layer"}
PKG_DATA = os.path.join(os.path.dirname(__file__), "..", "clp_klipper", "data")


def test_simulate_json_on_the_gzipped_bundled_file(capsys, tmp_path):
    f = os.path.join(PKG_DATA, "bellow_0.3.gcode.gz")
    assert main(["simulate", f, "--preset", "poor", "--layers", "6-11", "--json", "--report", str(tmp_path / "r")]) == 0
    res = json.loads(capsys.readouterr().out)
    assert KEYS <= set(res)
    assert res["layers"] == res["inspected"] == 6 and res["defects_injected"] > 0
    assert res["time_closed_loop_s"] >= res["time_open_loop_s"] > 0
    assert json.loads((tmp_path / "r" / "report.json").read_text())["summary"]["layers"] == 6


def test_simulate_open_loop_and_shadow(capsys, bundled_bellow):
    f = str(bundled_bellow(0.2))
    assert main(["simulate", f, "--open-loop", "--layers", "10-14", "--json"]) == 0
    opn = json.loads(capsys.readouterr().out)
    assert opn["inspected"] == 0 and opn["defects_remaining"] == opn["defects_injected"] and opn["time_overhead_pct"] == 0
    assert main(["simulate", f, "--shadow", "--layers", "10-14", "--json", "--set", "threshold=1"]) == 0
    sh = json.loads(capsys.readouterr().out)
    assert sh["inspected"] == 5 and sh["corrected_layers"] == sh["passes"] == 0
    assert sh["defects_injected"] == opn["defects_injected"]          # same seed, same defects


def test_simulate_bad_input_is_one_line(capsys, tmp_path, bundled_bellow):
    f = str(bundled_bellow(0.2))
    for argv, what in ((["simulate", str(tmp_path / "nope.gcode")], "nope.gcode"),
                       (["simulate", f, "--set", "threshold=0"], "threshold"),
                       (["simulate", f, "--set", "flow"], "KEY=VALUE"),
                       (["simulate", f, "--layers", "5-999"], "layers"),
                       (["simulate", f, "--profile", "pla"], "no profile")):
        assert main(argv) == 1
        err = capsys.readouterr().err.strip()
        assert what in err and len(err.splitlines()) == 1 and "Traceback" not in err
    bad = tmp_path / "bad.gcode.gz"
    bad.write_bytes(b"not gzip at all")
    assert main(["simulate", str(bad)]) == 1
    assert "gzip" in capsys.readouterr().err


def test_demo_quick_run_writes_reports_and_table(tmp_path):
    out = tmp_path / "demo"
    (out / "poor").mkdir(parents=True)
    stale = out / "poor" / "L999_raw.jpg"           # an earlier demo's frame: replaced, not piled up
    stale.write_bytes(b"old")
    mine = out / "poor" / "notes.txt"               # not ours: left alone
    mine.write_text("keep")
    res = subprocess.run([sys.executable, "-m", "clp_klipper", "demo", "--report", str(out), "--layers", "6"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    for name in ("good", "medium", "poor"):
        assert name in res.stdout
        rep = json.loads((out / name / "report.json").read_text())
        assert rep["summary"]["layers"] == 6 and rep["settings"]["preset"] == name
    summ = json.loads((out / "summary.json").read_text())
    assert set(summ["results"]) == {"good", "medium", "poor"}
    for t in summ["results"].values():
        assert t["defects_closed"] <= t["defects_open"]
    assert "100 %" in res.stderr                      # the progress bar reached the end
    assert str(out) in res.stdout
    assert not stale.exists() and mine.read_text() == "keep"
    size = sum(os.path.getsize(os.path.join(dp, f)) for dp, _, fs in os.walk(out) for f in fs)
    assert size < 100e6


def test_simulate_report_folder_that_cannot_be_written(capsys, tmp_path, bundled_bellow):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["simulate", str(bundled_bellow(0.2)), "--layers", "5-6", "--report", str(blocker / "sub")]) == 1
    err = capsys.readouterr().err
    assert "report folder" in err and len(err.strip().splitlines()) == 1
