"""The reader forgives what printers forgive: placeholders, truncated files, KISSlicer, gzip, folders.

Real slicer files from the corpus, cut or edited the way users and slicers damage them;
the KISSlicer file is written in that slicer's format (tests/data/kisslicer/README.md).
"""
from __future__ import annotations

import gzip
import re
import subprocess
import sys

import pytest

from clp_klipper.errors import ClpError, GcodeError
from clp_klipper.gcode.index import index_bytes, index_file
from clp_klipper.gcode.iron import iron_pass
from clp_klipper.gcode.prepare import prepare, prepare_file

from conftest import DATA, HERE

KISS = DATA / "kisslicer" / "two_heights.gcode"
PLACEHOLDER = b"G1 X0 Y{machine_depth}"


def clp(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "clp_klipper", *args], capture_output=True, text=True,
                          cwd=cwd, env={"PYTHONPATH": str(HERE.parent), "PATH": "/usr/bin:/bin"})


# ----------------------------------------------------------------------------- placeholders

@pytest.fixture
def cura_with_placeholder(corpus, tmp_path):
    """Cura's file whose end G-code kept `{machine_depth}` unexpanded (a user's custom end code)."""
    data = corpus("cura591_k1max.gcode").read_bytes()
    assert data.count(b"\nEND_PRINT\n") == 1
    p = tmp_path / "cura_placeholder.gcode"
    p.write_bytes(data.replace(b"\nEND_PRINT\n", b"\n" + PLACEHOLDER + b"\nEND_PRINT\n"))
    return p


def test_placeholder_in_end_gcode_is_indexed_with_a_warning(corpus, cura_with_placeholder):
    ref = index_file(corpus("cura591_k1max.gcode"))
    pf = index_file(cura_with_placeholder)
    assert [(L.z, L.line_start, L.extrusion_mm) for L in pf.layers] == \
        [(L.z, L.line_start, L.extrusion_mm) for L in ref.layers]
    line = cura_with_placeholder.read_bytes().split(b"\n").index(PLACEHOLDER) + 1
    (ph,) = pf.placeholders
    assert (ph.line, ph.word, ph.layer) == (line, "Y", None)
    (w,) = [w for w in pf.warnings if "placeholder" in w]
    assert f"line {line}" in w and "machine_depth" in w
    assert "Prusa-Firmware read Y as 0" in w and "Klipper stops at this line" in w


def test_placeholder_outside_layers_still_prepares(cura_with_placeholder):
    res = prepare(cura_with_placeholder.read_bytes())
    assert res.layers == 25 and any("placeholder" in w for w in res.warnings)
    assert PLACEHOLDER in res.data


def test_placeholder_inside_a_layer_refuses_the_rewrites_of_that_layer(corpus):
    data = corpus("cura591_k1max.gcode").read_bytes()
    pf0 = index_bytes(data)
    L = pf0.layers[4]
    lines = data.split(b"\n")
    k = L.line_start + 5                      # 1-based: a line inside layer 5
    assert lines[k - 1].startswith(b"G")
    lines.insert(k - 1, b"G1 X{bed_center_x} Y20 F3000")
    bad = b"\n".join(lines)
    pf = index_bytes(bad)
    assert [p.layer for p in pf.placeholders] == [5] and pf.placeholders[0].word == "X"
    with pytest.raises(GcodeError, match=r"layer 5.*placeholder") as ei:
        prepare(pf)
    assert ei.value.line == k
    with pytest.raises(GcodeError, match="placeholder"):
        iron_pass(pf, 5)
    assert iron_pass(pf, 6).gcode          # another layer does not depend on the line


def test_placeholder_in_an_mcode_is_named_too(corpus):
    data = corpus("cura591_k1max.gcode").read_bytes().replace(b"\nM104 S0\n", b"\nM104 S{material_standby}\n")
    pf = index_bytes(data)
    assert [p.word for p in pf.placeholders] == ["S"]


def test_malformed_numbers_are_still_refused():
    # not a placeholder: a damaged number, refused with its line as before
    with pytest.raises(GcodeError, match="malformed number after Y") as ei:
        index_bytes(b"G90\nM83\n;LAYER_CHANGE\nG1 Z0.2\nG1 X10 Y1.2.3\nG1 X5 Y5 E1\n")
    assert ei.value.line == 5


# ----------------------------------------------------------------------------- truncated files

def _cut(data: bytes, share: float) -> bytes:
    return data[: int(len(data) * share)]


def test_first_30_percent_of_a_prusaslicer_file_warns(corpus):
    data = corpus("prusaslicer260_minicube.gcode").read_bytes()
    whole = index_bytes(data)
    assert whole.truncated == [] and not any("truncated" in w for w in whole.warnings)
    cut = _cut(data, 0.3)
    assert not cut.endswith(b"\n")
    pf = index_bytes(cut)
    assert len(pf.layers) < len(whole.layers)
    assert any("cut mid-line" in s for s in pf.truncated)
    assert any("footer" in s for s in pf.truncated)
    (w,) = [w for w in pf.warnings if "truncated" in w]
    assert f"layer {len(pf.layers)}" in w


def test_cut_at_a_line_end_still_warns(corpus):
    data = corpus("prusaslicer260_minicube.gcode").read_bytes()
    cut = data[: data.rfind(b"\n", 0, len(data) // 2) + 1]
    pf = index_bytes(cut)
    assert not any("mid-line" in s for s in pf.truncated) and any("footer" in s for s in pf.truncated)


def test_cura_header_layer_count(corpus):
    data = corpus("cura591_k1max.gcode").read_bytes()
    assert re.search(rb";LAYER_COUNT:25\b", data)
    pf = index_bytes(_cut(data, 0.5))
    assert any("header announces 25" in s for s in pf.truncated)


@pytest.mark.parametrize("name", ["bambustudio011002_k1max.gcode", "crealityprint514_k1max.gcode",
                                  "cura4100_cancel.gcode", "cura591_k1max.gcode", "ideamaker514.gcode",
                                  "orcaslicer230b2.gcode", "prusaslicer260_minicube.gcode",
                                  "prusaslicer274_screw_arcs.gcode", "simplify3d412_dsf.gcode",
                                  "superslicer2356_cancel.gcode"])
def test_whole_corpus_files_are_not_truncated_and_cut_ones_are(corpus, name):
    data = corpus(name).read_bytes()
    assert index_bytes(data).truncated == []
    assert index_bytes(_cut(data, 0.6)).truncated != []


def test_prepare_says_the_file_is_truncated(corpus, tmp_path):
    p = tmp_path / "cut.gcode"
    p.write_bytes(_cut(corpus("prusaslicer260_minicube.gcode").read_bytes(), 0.3))
    res = clp("prepare", str(p), "-o", str(tmp_path / "out.gcode"))
    assert res.returncode == 0, res.stderr
    assert "truncated" in res.stderr and "warning:" in res.stderr
    res = clp("layers", str(p))
    assert res.returncode == 0 and "truncated" in res.stdout


# ----------------------------------------------------------------------------- KISSlicer

def test_kisslicer_objects_with_two_layer_heights():
    pf = index_file(KISS)
    text = KISS.read_text()
    blocks = [(float(a), float(b)) for a, b in re.findall(r"^; BEGIN_LAYER_OBJECT z=([\d.]+) z_thickness=([\d.]+)",
                                                          text, re.M)]
    assert pf.slicer == "KISSlicer 2.0.3" and pf.dialect == "kisslicer"
    assert len(blocks) == 15 and len({z for z, _ in blocks}) == 12   # fewer Z levels than layers
    assert [(L.z, L.height) for L in pf.layers] == blocks
    for L in pf.layers:
        # the external perimeter only ('Perimeter Path'), of the one object of that block
        (lp,) = L.loops
        x0 = 10.0 if L.height == 0.2 else 50.0
        assert lp.closed and lp.points[:, 0].min() == pytest.approx(x0) and lp.points[:, 0].max() == pytest.approx(x0 + 20)
        assert L.bbox == pytest.approx((x0, 10.0, x0 + 20, 30.0))
    assert not any("markers" in w for w in pf.warnings)


def test_kisslicer_prepares(tmp_path):
    res = prepare(KISS.read_bytes())
    assert res.layers == 15 and res.data.count(b"\nCAPTURE_LAYER ") == 15


# ----------------------------------------------------------------------------- gzip and folders

@pytest.fixture
def gz_file(corpus, tmp_path):
    src = corpus("prusaslicer260_minicube.gcode")
    p = tmp_path / "minicube.gcode.gz"
    p.write_bytes(gzip.compress(src.read_bytes()))
    return src, p


def test_gzip_reads_everywhere_a_read_is_enough(gz_file):
    src, gz = gz_file
    a, b = index_file(src), index_file(gz)
    assert [(L.z, L.byte_start, L.extrusion_mm) for L in a.layers] == [(L.z, L.byte_start, L.extrusion_mm) for L in b.layers]
    res = clp("layers", str(gz), "--json")
    assert res.returncode == 0, res.stderr
    res = clp("iron", str(gz), "--layer", "3")
    assert res.returncode == 0 and "G1 " in res.stdout, res.stderr
    assert res.stdout == clp("iron", str(src), "--layer", "3").stdout


def test_gzip_in_place_prepare_says_what_to_do(gz_file, tmp_path):
    _, gz = gz_file
    before = gz.read_bytes()
    res = clp("prepare", str(gz))
    assert res.returncode == 1 and "gzip" in res.stderr and "-o" in res.stderr
    assert gz.read_bytes() == before and not (tmp_path / "minicube.gcode.gz.orig").exists()
    out = tmp_path / "prepared.gcode"
    res = clp("prepare", str(gz), "-o", str(out))
    assert res.returncode == 0, res.stderr
    assert out.read_bytes().count(b"\nCAPTURE_LAYER ") == 120


def test_broken_gzip_is_named(tmp_path):
    p = tmp_path / "broken.gcode.gz"
    p.write_bytes(gzip.compress(b"G90\nG1 X1 Y1\n" * 1000)[:-40])
    with pytest.raises(GcodeError, match="gzip"):
        index_file(p)


@pytest.mark.parametrize("cmd", [("layers",), ("iron", "--layer", "1"), ("prepare",)])
def test_a_directory_gets_a_clear_message(tmp_path, cmd):
    d = tmp_path / "prints"
    d.mkdir()
    res = clp(cmd[0], str(d), *cmd[1:])
    assert res.returncode == 1 and "is a directory" in res.stderr and "Traceback" not in res.stderr
    with pytest.raises(ClpError, match="is a directory"):
        prepare_file(d)


def test_render_and_detect_read_a_gcode_gz(tmp_path, capsys):
    """--gcode takes the bundled .gcode.gz as it is: the same frame and the same verdict as the plain file."""
    import json as _json

    from clp_klipper.cli import main

    from conftest import PACKAGE_DATA

    cal = str(HERE.parent / "config" / "camera.example.yaml")
    gz = PACKAGE_DATA / "bellow_0.2.gcode.gz"
    plain = tmp_path / "bellow_0.2.gcode"
    plain.write_bytes(gzip.decompress(gz.read_bytes()))
    outs = []
    for src in (gz, plain):
        img = tmp_path / f"{src.name}.png"
        assert main(["render", "--gcode", str(src), "--layer", "30", "--calibration", cal, "--defects", "2",
                     "--seed", "2", "-o", str(img)]) == 0
        capsys.readouterr()
        assert main(["detect", str(img), "--gcode", str(src), "--layer", "30", "--calibration", cal, "--json"]) == 0
        doc = _json.loads(capsys.readouterr().out)
        outs.append((img.read_bytes(), doc["count"], doc["defects"]))
    assert outs[0] == outs[1]
