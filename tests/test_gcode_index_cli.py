"""`clp layers`: the JSON a script reads, the table a person reads, and one-line errors."""
from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest


def clp(*args):
    return subprocess.run([sys.executable, "-m", "clp_klipper", *args], capture_output=True, text=True, timeout=120)


def test_layers_json_shape(bundled_bellow):
    path = bundled_bellow(0.3)
    res = clp("layers", str(path), "--json")
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    assert set(doc) == {"slicer", "e_mode", "total_time_s", "layers"}
    assert doc["slicer"] == "PrusaSlicer 2.5.0" and doc["e_mode"] == "relative"
    text = open(path).read()
    assert len(doc["layers"]) == text.count(";LAYER_CHANGE")
    first = doc["layers"][0]
    assert set(first) == {"index", "z", "height", "lines", "perimeter_loops", "bbox", "time_s", "objects"}
    assert first["index"] == 1 and first["z"] == 0.3 and first["height"] == 0.3
    assert isinstance(first["lines"], int) and isinstance(first["perimeter_loops"], int)
    assert first["perimeter_loops"] >= 1 and len(first["bbox"]) == 4
    assert sum(L["lines"] for L in doc["layers"]) < text.count("\n")
    assert doc["total_time_s"] >= sum(L["time_s"] for L in doc["layers"]) - 1


def test_layers_table(corpus):
    res = clp("layers", str(corpus("orcaslicer230b2.gcode")))
    assert res.returncode == 0, res.stderr
    out = res.stdout.splitlines()
    assert "OrcaSlicer 2.3.0-beta2" in out[0] and "190 layers" in out[0]
    rows = [ln for ln in out if re.match(r"\s+\d+\s+\d", ln)]
    assert len(rows) == 190 and "AzulTileTray" in rows[0]


@pytest.mark.parametrize("content, needle", [
    (b"", "empty file"), (b"\x00\x01\x02" * 100, "not a text G-code"),
    (b"G90\nG1 X1.2.3 E1\n", ":2: malformed number"), (b"just some words\n", "not a G-code file"),
])
def test_bad_input_one_line_nonzero(tmp_path, content, needle):
    p = tmp_path / "in.gcode"
    p.write_bytes(content)
    res = clp("layers", str(p))
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in res.stderr


def test_missing_file(tmp_path):
    res = clp("layers", str(tmp_path / "nope.gcode"), "--json")
    assert res.returncode == 1 and "no such file" in res.stderr and res.stdout == ""
