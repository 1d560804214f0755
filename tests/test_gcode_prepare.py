"""`clp prepare`: hooks after every layer, idempotent, every original line kept, the wipe as its own object."""
from __future__ import annotations

import json
import math
import os
import re

import pytest

from clp_klipper.cli import main
from clp_klipper.errors import ClpError, GcodeError
from clp_klipper.gcode.index import index_bytes
from clp_klipper.gcode.lineparse import parse_line
from clp_klipper.gcode.prepare import MARK, is_prepared, prepare, prepare_bytes, prepare_file
from clp_klipper.gcode.wipe import WIPE_OBJECT, union_bbox, wipe_stroke_from_params
from conftest import CORPUS_FILES
from test_gcode_iron_interp import Interp

INSERTED = re.compile(r"^(CAPTURE_LAYER |WIPE_Z |; clp-klipper prepared |; clp wipe: |EXCLUDE_OBJECT_(START|END|DEFINE) NAME=|"
                      r"; (stop )?printing object |M486 S|;MESH:)")


def strip_inserted(prepared: bytes, original: bytes) -> bytes:
    """Remove inserted lines by walking both files: every original line must come back, in order."""
    orig = original.splitlines(keepends=True)
    out = []
    k = 0
    for line in prepared.splitlines(keepends=True):
        if k < len(orig) and line == orig[k]:
            out.append(line)
            k += 1
        else:
            assert INSERTED.match(line.decode()), f"unexpected inserted line {line!r}"
    return b"".join(out)


def part_key(moves):
    """What the part's print is made of: every extrusion (where to, how much, how fast) and every retraction."""
    return [(m.end if m.kind == "extrude" else None, round(m.e, 6), m.f, m.kind) for m in moves if m.kind != "travel"]


def hook_lines(data: bytes) -> list[tuple[int, str]]:
    return [(k, l) for k, l in enumerate(data.decode().splitlines(), 1) if l.startswith(("CAPTURE_LAYER", "WIPE_Z"))]


def expand_and_run(data: bytes, start: Interp | None = None) -> tuple[Interp, list, list]:
    """Run a prepared file with WIPE_Z expanded into its stroke (as the macro does); part moves and wipe moves apart."""
    it = start or Interp()
    part, wipe = [], []
    for line in data.decode().splitlines():
        n0 = len(it.moves)
        if line.startswith("WIPE_Z "):
            it.run(wipe_stroke_from_params(dict(parse_line(line).words)))
            wipe += it.moves[n0:]
        else:
            it.step(line)
            part += it.moves[n0:]
    return it, part, wipe


@pytest.fixture(scope="module")
def bellow_bytes(bundled_bellow):
    return bundled_bellow(0.2).read_bytes()


def test_hooks_after_every_layer(bellow_bytes):
    pf = index_bytes(bellow_bytes)
    res = prepare(pf)
    out = res.data
    assert not res.already_prepared and res.layers == len(pf.layers)
    lines = out.decode().splitlines()
    assert lines[1].startswith(MARK.decode()) and lines[0] == bellow_bytes.decode().splitlines()[0]
    hooks = hook_lines(out)
    assert len(hooks) == 2 * len(pf.layers)
    caps = [parse_line(l) for _, l in hooks if l.startswith("CAPTURE_LAYER")]
    wipes = [parse_line(l) for _, l in hooks if l.startswith("WIPE_Z")]
    for lay, cap, wz in zip(pf.layers, caps, wipes):
        assert int(cap.param("LAYER")) == lay.index == int(wz.param("LAYER"))
        assert float(cap.param("Z")) == pytest.approx(lay.z) == float(wz.param("Z"))
        assert float(wz.param("HEIGHT")) == pytest.approx(lay.height)
        bb = [float(cap.param(k)) for k in ("XMIN", "YMIN", "XMAX", "YMAX")]
        assert bb == pytest.approx(list(lay.bbox), abs=1e-3)
        for key in ("X", "Y", "SIZE", "WIDTH", "E_PER_MM", "F"):
            assert wz.param(key) is not None
    # Right after the layer's last line: the line before each CAPTURE_LAYER is that layer's last line.
    orig_lines = bellow_bytes.decode().splitlines()
    for lay, (k, _) in zip(pf.layers, [h for h in hooks if h[1].startswith("CAPTURE_LAYER")]):
        assert lines[k - 2] == orig_lines[lay.line_end - 1]
    assert strip_inserted(out, bellow_bytes) == bellow_bytes


def test_idempotent_and_marked(bellow_bytes):
    once = prepare_bytes(bellow_bytes)
    assert is_prepared(once) and not is_prepared(bellow_bytes)
    twice = prepare(once)
    assert twice.already_prepared and twice.data == once
    # The index reads the prepared file as the same print.
    a, b = index_bytes(bellow_bytes), index_bytes(once)
    assert [(l.index, l.z) for l in a.layers] == [(l.index, l.z) for l in b.layers]
    assert b.prepared


def test_part_untouched_and_wipe_clear_of_it(bellow_bytes):
    pf = index_bytes(bellow_bytes)
    out = prepare_bytes(pf)
    orig = Interp().run(bellow_bytes)
    it, part, wipe = expand_and_run(out)
    key = part_key
    assert key(part) == key(orig.moves)   # the part prints exactly as before (extrusions and retractions)
    u = union_bbox(pf)
    bed = pf.bed or (0, 0, 250, 210)
    strokes = [m for m in wipe if m.kind == "extrude"]
    assert len(strokes) == 3 * len(pf.layers)
    for m in wipe:
        for x, y in m.pts:
            assert bed[0] <= x <= bed[2] and bed[1] <= y <= bed[3]
    for m in strokes:   # never on the part: the clearance is kept from the wall's edge
        for x, y in m.pts:
            dx = max(u[0] - x, x - u[2], 0)
            dy = max(u[1] - y, y - u[3], 0)
            assert math.hypot(dx, dy) >= 5.0 + 0.2 - 1e-6
    # The tower grows to the part's height, one stroke per layer at that layer's Z.
    zs = sorted({round(m.end[2], 4) for m in strokes})
    assert zs == sorted({round(l.z, 4) for l in pf.layers})
    # Wipe retractions balance.
    assert abs(sum(m.e for m in wipe if m.kind != "extrude")) < 1e-9


@pytest.mark.slicer
def test_absolute_e_file(slice_bellow):
    path = slice_bellow(0.2, relative_e=False)
    data = path.read_bytes()
    out = prepare_bytes(data)
    w = [parse_line(l) for _, l in hook_lines(out) if l.startswith("WIPE_Z")]
    assert all(g.param("ABS_E") == "1" for g in w)
    orig = Interp().run(data)
    it, part, wipe = expand_and_run(out)
    key = part_key
    assert key(part) == key(orig.moves)
    assert it.e == pytest.approx(orig.e, abs=1e-5) and it.abs_e == orig.abs_e


def _objects_along(data: bytes, scheme: str):
    """(object active at each move, object at each hook) under Klipper/Prusa-comment label semantics."""
    cur = None
    per_move, at_hook = [], []
    for line in data.decode().splitlines():
        s = line.strip()
        if scheme == "klipper" and s.startswith("EXCLUDE_OBJECT_START NAME="):
            cur = s.split("=", 1)[1]
        elif scheme == "klipper" and s.startswith("EXCLUDE_OBJECT_END"):
            cur = None
        elif scheme == "prusa" and s.startswith("; printing object "):
            cur = s[len("; printing object "):]
        elif scheme == "prusa" and s.startswith("; stop printing object"):
            cur = None
        elif s.startswith(("CAPTURE_LAYER", "WIPE_Z")):
            at_hook.append((s.split()[0], cur))
        elif re.match(r"G[0-3] ", s):
            per_move.append(cur)
    return per_move, at_hook


@pytest.mark.parametrize("name,scheme", [("orcaslicer230b2.gcode", "klipper"), ("crealityprint514_k1max.gcode", "klipper"),
                                         ("superslicer2356_cancel.gcode", "prusa")])
def test_wipe_is_its_own_object(corpus, name, scheme):
    data = corpus(name).read_bytes()
    res = prepare(data)
    out = res.data
    assert res.scheme == scheme
    assert strip_inserted(out, data) == data
    before, _ = _objects_along(data, scheme)
    after, hooks = _objects_along(out, scheme)
    assert after == before   # every move of the part stays in its own object
    assert hooks and all(obj is None for cmd, obj in hooks if cmd == "CAPTURE_LAYER")
    assert all(obj == WIPE_OBJECT for cmd, obj in hooks if cmd == "WIPE_Z")
    if scheme == "klipper":
        lines = out.decode().splitlines()
        defs = [k for k, l in enumerate(lines) if l.startswith("EXCLUDE_OBJECT_DEFINE")]
        assert lines[defs[-1]].startswith(f"EXCLUDE_OBJECT_DEFINE NAME={WIPE_OBJECT} CENTER=")
        assert defs[-1] < min(k for k, l in enumerate(lines) if l.startswith("EXCLUDE_OBJECT_START"))


@pytest.mark.parametrize("name", CORPUS_FILES)
def test_every_corpus_slicer(corpus, name):
    data = corpus(name).read_bytes()
    pf = index_bytes(data)
    res = prepare(pf)
    assert res.layers == len([l for l in pf.layers if l.bbox]) > 0
    assert strip_inserted(res.data, data) == data
    assert len(hook_lines(res.data)) == 2 * res.layers
    assert prepare(res.data).already_prepared
    bed = pf.bed
    if bed:
        x0, y0, x1, y1 = res.plan.bbox
        assert bed[0] < x0 and x1 < bed[2] and bed[1] < y0 and y1 < bed[3]


def test_prepare_file_in_place_keeps_original(tmp_path, bellow_bytes):
    f = tmp_path / "part.gcode"
    f.write_bytes(bellow_bytes)
    os.chmod(f, 0o640)
    res = prepare_file(f)
    assert not res.already_prepared
    assert (tmp_path / "part.gcode.orig").read_bytes() == bellow_bytes
    assert is_prepared(f.read_bytes()) and oct(f.stat().st_mode & 0o777) == "0o640"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["part.gcode", "part.gcode.orig"]   # no temp files left
    # Again: nothing changes, the .orig stays the true original.
    prepared = f.read_bytes()
    assert prepare_file(f).already_prepared
    assert f.read_bytes() == prepared and (tmp_path / "part.gcode.orig").read_bytes() == bellow_bytes


def test_prepare_file_to_output_and_no_keep(tmp_path, bellow_bytes):
    f = tmp_path / "in.gcode"
    f.write_bytes(bellow_bytes)
    prepare_file(f, tmp_path / "out.gcode")
    assert f.read_bytes() == bellow_bytes and is_prepared((tmp_path / "out.gcode").read_bytes())
    prepare_file(f, keep_original=False)
    assert not (tmp_path / "in.gcode.orig").exists() and is_prepared(f.read_bytes())


def test_bad_input(tmp_path):
    with pytest.raises(ClpError, match="no such file"):
        prepare_file(tmp_path / "missing.gcode")
    hooked = b"G90\nM83\n;LAYER_CHANGE\n;Z:0.2\nG1 Z0.2 F600\nG1 X10 Y10 F3000\nG1 X20 Y10 E1 F1200\nCAPTURE_LAYER LAYER=1\n"
    with pytest.raises(GcodeError, match="already calls CAPTURE_LAYER"):
        prepare(hooked)
    bad = tmp_path / "notes.gcode"
    bad.write_bytes(b"this is not g-code\n")
    with pytest.raises(ClpError):
        prepare_file(bad)
    assert bad.read_bytes() == b"this is not g-code\n" and not (tmp_path / "notes.gcode.orig").exists()


def test_cli(tmp_path, bellow_bytes, capsys):
    f = tmp_path / "p.gcode"
    f.write_bytes(bellow_bytes)
    assert main(["prepare", str(f), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["layers"] > 100 and d["wipe"]["size"] == 20.0 and d["original"].endswith(".orig")
    assert main(["prepare", str(f)]) == 0
    assert "already prepared" in capsys.readouterr().out
    assert main(["prepare", str(tmp_path / "nope.gcode")]) == 1
    err = capsys.readouterr().err.strip()
    assert "no such file" in err and len(err.splitlines()) == 1
    g = tmp_path / "q.gcode"
    g.write_bytes(bellow_bytes)
    assert main(["prepare", str(g), "--wipe-size", "500"]) == 1
    assert "wipe size" in capsys.readouterr().err and g.read_bytes() == bellow_bytes


def test_m486_and_crlf():
    from test_gcode_iron import m486_file

    data = m486_file()
    res = prepare(data)
    assert res.scheme == "m486"
    lines = res.data.decode().splitlines()
    k = lines.index(next(l for l in lines if l.startswith("WIPE_Z")))
    assert lines[k - 1] == 'M486 S2 A"clp_wipe"' and lines[k + 1] == "M486 S-1"   # the next free id, named like the file
    assert strip_inserted(res.data, data) == data
    crlf = data.replace(b"\n", b"\r\n")
    res = prepare(crlf)
    assert strip_inserted(res.data, crlf) == crlf and res.data.count(b"\r\n") == res.data.count(b"\n")


def test_relative_xyz_at_a_layer_end_is_refused():
    data = (b"G90\nM83\n;LAYER_CHANGE\n;Z:0.2\nG1 Z0.2 F600\nG1 X10 Y10 F3000\nG1 X20 Y10 E1 F1200\nG91\n"
            b";LAYER_CHANGE\n;Z:0.4\nG1 Z0.2 F600\nG1 X-10 E1 F1200\n")
    with pytest.raises(GcodeError, match="G91"):
        prepare(data)


def test_atomic_write_keeps_modes_and_leaves_nothing_behind(tmp_path, monkeypatch):
    import os
    import stat

    from clp_klipper.gcode import prepare as prep

    new = tmp_path / "new.txt"
    prep.atomic_write(new, b"one")
    assert new.read_bytes() == b"one"
    assert stat.S_IMODE(new.stat().st_mode) == 0o666 & ~prep._UMASK     # not mkstemp's 0600
    os.chmod(new, 0o640)
    prep.atomic_write(new, b"two")
    assert new.read_bytes() == b"two" and stat.S_IMODE(new.stat().st_mode) == 0o640
    # a failing write leaves the old file whole and no temporary
    def boom(*a):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(prep.os, "fsync", boom)
    with pytest.raises(OSError):
        prep.atomic_write(new, b"three")
    assert new.read_bytes() == b"two" and sorted(p.name for p in tmp_path.iterdir()) == ["new.txt"]
