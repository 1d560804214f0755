"""Whole-layer ironing on real slicer G-code, checked by an independent interpreter.

For a layer N the main print is run up to the end of N (state S). The ironing
pass is then run from S; it must extrude flow x the layer's extrusion at
speed x its feedrates along the same toolpath, keep Z, stay on the bed, balance
its retractions, and leave the machine exactly in S — checked by running the
next layer from both states and comparing every move.
"""
from __future__ import annotations

import math

import pytest

from clp_klipper.errors import ClpError, GcodeError
from clp_klipper.gcode.index import index_bytes, index_file
from clp_klipper.gcode.iron import iron_layer, iron_pass, iron_stats
from conftest import CORPUS_FILES
from test_gcode_iron_interp import Interp, extruded, non_print_e

_STATES: dict = {}


def layer_states(pf, upto: int | None = None):
    """Interpreter states at layer starts and ends, run once per file from its first line (up to layer `upto`)."""
    key = (pf.path, len(pf.data))
    st = _STATES.setdefault(key, {"it": Interp(), "pos": 0, "starts": [], "ends": []})
    data = bytes(pf.data)
    upto = len(pf.layers) if upto is None else min(upto, len(pf.layers))
    it = st["it"]
    for lay in pf.layers[len(st["ends"]):upto]:
        it.run(data[st["pos"]:lay.byte_start])
        st["starts"].append(it.copy())
        n = len(it.moves)
        it.run(data[lay.byte_start:lay.byte_end])
        st["ends"].append((it.copy(), it.moves[n:]))
        it.moves = []
        st["pos"] = lay.byte_end
    return st["starts"], st["ends"]


def check_pass(pf, n, text, flow=0.2, speed=0.6, bed=None, excluded_moves=None):
    """Execute the pass from the state after layer n and check everything the brief promises."""
    lay = pf.layer(n)
    starts, ends = layer_states(pf, n)
    after, main_moves = ends[n - 1]
    it = after.copy()
    it.run(text)
    iron = it.moves
    main_x = [m for m in main_moves if m.kind == "extrude"]
    if excluded_moves is not None:
        main_x = [m for m in main_x if not excluded_moves(m)]
    iron_x = [m for m in iron if m.kind == "extrude"]
    # Same printing toolpath, in order, flow x its extrusion, speed x its feedrate, arcs kept.
    assert len(iron_x) == len(main_x)
    for a, b in zip(main_x, iron_x):
        assert math.dist(a.end[:2], b.end[:2]) < 1e-3 and abs(a.end[2] - b.end[2]) < 1e-3
        assert b.cmd == a.cmd
        assert b.e == pytest.approx(flow * a.e, abs=2e-5)
        assert b.f == pytest.approx(speed * a.f, abs=0.06)
        assert b.length == pytest.approx(a.length, rel=1e-3, abs=1e-3)
    assert extruded(iron) == pytest.approx(flow * extruded(main_x), rel=0.01)
    if excluded_moves is None:
        assert extruded(iron) == pytest.approx(flow * lay.extrusion_mm, rel=0.01)
    # Travels inside the toolpath are the layer's own, unchanged (end and feedrate).
    if excluded_moves is None and main_x:
        k0, k1 = main_moves.index(main_x[0]), main_moves.index(main_x[-1])
        main_travels = [(m.end, m.f) for m in main_moves[k0:k1] if m.kind == "travel" and m.end[:2] != m.start[:2]]
        iron_travels = iter([(m.end, m.f) for m in iron if m.kind == "travel"])
        for end, f in main_travels:   # a subsequence: hops may add travels, none is lost or changed
            assert any(math.dist(end, e2) < 1e-3 and abs(f - f2) < 0.06 for e2, f2 in iron_travels)
    # Never below the layer (in vase mode: below the lowest Z the spiral printed at), never off the bed.
    floor = min([lay.z] + [m.start[2] for m in main_x]) if pf.vase_mode else lay.z
    for m in iron:
        assert m.end[2] >= floor - 1e-9, m.line
    if bed is not None:
        for m in iron:
            for x, y in m.pts:
                assert bed[0] - 1e-6 <= x <= bed[2] + 1e-6 and bed[1] - 1e-6 <= y <= bed[3] + 1e-6, m.line
    # Retractions balanced: the filament ends where it started.
    assert abs(non_print_e(iron)) < 1e-4
    assert it.fw == after.fw
    # The machine is left exactly as the main print expects it after the layer ...
    assert it.state() == after.state()
    # ... so the next layer runs the same with or without the pass.
    if n < len(pf.layers):
        nxt = pf.layers[n]
        data = bytes(pf.data)
        a = after.copy().run(data[lay.byte_end:nxt.byte_end])
        b = it.copy().run(data[lay.byte_end:nxt.byte_end])
        assert [(m.end, round(m.e, 6), m.f) for m in a.moves] == [(m.end, round(m.e, 6), m.f) for m in b.moves]
        assert a.state() == b.state()
    return iron


@pytest.fixture(scope="module")
def bellow02(bundled_bellow):
    return index_file(str(bundled_bellow(0.2)))


def _bed(pf):
    return pf.bed or (0.0, 0.0, 250.0, 210.0)


def test_whole_layer_bellows_relative_e(bellow02):
    pf = bellow02
    assert pf.e_mode == "relative"
    for n in (1, 2, len(pf.layers) // 2, len(pf.layers)):
        text = iron_layer(pf, n, bed=_bed(pf))
        check_pass(pf, n, text, bed=_bed(pf))
        assert "G92 E" in text and text.count("\nG90\n") >= 1 and "M83" in text


def test_summary_time_and_extrusion(bellow02):
    pf = bellow02
    res = iron_pass(pf, 10)
    assert res.extrusion_mm == pytest.approx(0.2 * pf.layer(10).extrusion_mm, rel=1e-6)
    assert res.source_extrusion_mm == pytest.approx(pf.layer(10).extrusion_mm, rel=1e-6)
    # At 60 % speed the printing moves take 1/0.6 x as long; hops add a little.
    assert res.time_s / res.source_time_s == pytest.approx(1 / 0.6, rel=0.05)
    assert iron_stats(pf, 10)["moves"] == res.moves > 100


def test_other_flow_and_speed(bellow02):
    pf = bellow02
    text = iron_layer(pf, 5, flow=0.5, speed=0.3)
    check_pass(pf, 5, text, flow=0.5, speed=0.3)
    text = iron_layer(pf, 5, flow=1.0, speed=1.0)
    check_pass(pf, 5, text, flow=1.0, speed=1.0)


@pytest.mark.slicer
def test_whole_layer_absolute_e(slice_bellow):
    path = slice_bellow(0.2, relative_e=False)
    pf = index_file(str(path))
    assert pf.e_mode == "absolute"
    for n in (1, len(pf.layers) // 2):
        text = iron_layer(pf, n)
        check_pass(pf, n, text)
        lines = text.splitlines()
        assert lines[-1].startswith("; clp iron") and any(l.startswith("M82") for l in lines[-5:])
        # Rebased: the E coordinate the main print expects is restored exactly.
        g92 = [l for l in lines if l.startswith("G92 E")]
        assert g92 and float(g92[-1][5:]) == pytest.approx(pf.layer(n).end_state.e, abs=1e-5)


def test_arcs_stay_arcs(corpus):
    pf = index_file(str(corpus("prusaslicer274_screw_arcs.gcode")))
    arcs = [l.index for l in pf.layers if b"\nG2 " in pf.layer_text(l.index) or b"\nG3 " in pf.layer_text(l.index)]
    assert arcs
    for n in (arcs[0], arcs[len(arcs) // 2]):
        text = iron_layer(pf, n)
        iron = check_pass(pf, n, text)
        assert sum(m.cmd in ("G2", "G3") and m.kind == "extrude" for m in iron) > 0


@pytest.mark.slicer
@pytest.mark.parametrize("variant", [("--retract-lift", "0.4", "--wipe", "--retract-before-wipe", "70%"),
                                     ("--use-firmware-retraction",), ("--retract-length", "0"),
                                     ("--spiral-vase", "--perimeters", "1", "--top-solid-layers", "0",
                                      "--fill-density", "0")])
def test_prusaslicer_variants(slice_bellow, variant):
    """Z-hops with wipe-while-retracting, firmware retraction, no retraction, vase mode — each sliced now."""
    pf = index_file(str(slice_bellow(0.2, extra=variant)))
    for n in (2, len(pf.layers) // 2):
        check_pass(pf, n, iron_layer(pf, n), bed=pf.bed)
    if "--use-firmware-retraction" in variant:
        assert pf.uses_fw_retract and "G10" in iron_layer(pf, 5) and "G11" in iron_layer(pf, 5)
    if "--retract-length" in variant:
        assert "E-" not in iron_layer(pf, 5)   # no retraction in the file: none in the pass either
    if "--spiral-vase" in variant:
        assert pf.vase_mode


@pytest.mark.parametrize("name", CORPUS_FILES)
def test_every_corpus_slicer(corpus, name):
    """Ten slicers' real files: a first layer and a middle layer each."""
    pf = index_file(str(corpus(name)))
    for n in sorted({2, len(pf.layers) // 2}):
        check_pass(pf, n, iron_layer(pf, n), bed=pf.bed)


def test_excluded_object_is_skipped(corpus):
    pf = index_file(str(corpus("superslicer2356_cancel.gcode")))
    n = 3
    res_all = iron_pass(pf, n)
    data = pf.layer_text(n).decode()
    assert "; printing object cube_1" in data and "cylinder_2" in data
    res = iron_pass(pf, n, excluded=["cylinder_2 id:1 copy 0"])
    assert res.skipped_objects and res.extrusion_mm < res_all.extrusion_mm
    # Independently: the moves the main print makes inside the cylinder's sections are the ones missing.
    it = layer_states(pf, n)[0][n - 1].copy()
    inside, obj = [], None
    for line in data.splitlines():
        if line.startswith("; printing object "):
            obj = line[len("; printing object "):]
        elif line.startswith("; stop printing object"):
            obj = None
        n0 = len(it.moves)
        it.step(line)
        if len(it.moves) > n0 and obj and obj.startswith("cylinder_2"):
            inside.append(it.moves[-1].end)
    assert inside
    excl = lambda m: any(math.dist(m.end, p) < 1e-9 for p in inside)
    check_pass(pf, n, res.gcode, excluded_moves=excl)


def test_excluded_object_klipper_labels(corpus):
    pf = index_file(str(corpus("crealityprint514_k1max.gcode")))
    names = set()
    for lay in pf.layers[:3]:
        for line in pf.layer_text(lay.index).decode().splitlines():
            if line.startswith("EXCLUDE_OBJECT_START NAME="):
                names.add(line.split("=", 1)[1].strip())
    assert names
    n = 2
    res = iron_pass(pf, n, excluded=list(names))
    assert res.empty and "nothing to iron" in res.gcode
    Interp().run(res.gcode)  # comment only
    assert all(l.startswith(";") for l in res.gcode.splitlines())


def test_local_ironing_keeps_only_nearby_toolpath(bellow02):
    pf = bellow02
    n = 20
    lay = pf.layer(n)
    x0, y0, x1, y1 = lay.bbox
    pts = [(x0, (y0 + y1) / 2), ((x0 + x1) / 2, y1)]
    res = iron_pass(pf, n, points=pts, margin=3.0, bed=_bed(pf))
    after, main_moves = layer_states(pf, n)[1][n - 1]
    it = after.copy().run(res.gcode)
    ex = [m for m in it.moves if m.kind == "extrude"]
    assert ex and res.local
    for m in ex:   # every kept piece is within the margin of a point (its ends and middle)
        for p in (m.start, m.end):
            assert min(math.dist(p[:2], q) for q in pts) <= 3.0 + 1e-3
        assert m.e == pytest.approx(0.2 * _source_e_per_mm(main_moves, m) * m.length, rel=0.02, abs=2e-5)
    assert 0 < res.extrusion_mm < 0.2 * lay.extrusion_mm * 0.5
    assert abs(non_print_e(it.moves)) < 1e-4
    assert it.state() == after.state()
    for m in it.moves:
        assert m.end[2] >= lay.z - 1e-9
    # Travel between pieces that are apart is a hop: lifted above the layer, retracted before.
    hops = [m for m in it.moves if m.kind == "travel" and m.end[2] > lay.z + 0.5]
    assert len(hops) >= res.hops - 1 >= 1


def _source_e_per_mm(main_moves, piece):
    """E per mm of the original move the piece lies on."""
    best = None
    for m in main_moves:
        if m.kind != "extrude" or m.cmd != "G1":
            continue
        a, b = m.start[:2], m.end[:2]
        L = math.dist(a, b)
        if L < 1e-9:
            continue
        d = max(_seg_dist(piece.start[:2], a, b), _seg_dist(piece.end[:2], a, b))
        if d < 1e-3 and (best is None or d < best[0]):
            best = (d, m.e / L)
    assert best is not None
    return best[1]


def _seg_dist(p, a, b):
    ax, ay = b[0] - a[0], b[1] - a[1]
    t = max(0.0, min(1.0, ((p[0] - a[0]) * ax + (p[1] - a[1]) * ay) / (ax * ax + ay * ay)))
    return math.dist(p, (a[0] + t * ax, a[1] + t * ay))


def test_local_ironing_far_from_toolpath_is_empty(bellow02):
    res = iron_pass(bellow02, 5, points=[(5.0, 5.0)], margin=2.0)
    assert res.empty and "within the margin" in res.gcode


def test_bad_inputs(bellow02):
    pf = bellow02
    for kw in ({"flow": 0}, {"flow": 1.5}, {"speed": 0}, {"speed": -1}, {"points": [(1, 1)], "margin": 0}):
        with pytest.raises(ClpError):
            iron_layer(pf, 2, **kw)
    with pytest.raises(GcodeError, match="no layer 0"):
        iron_layer(pf, 0)
    with pytest.raises(GcodeError, match="no layer"):
        iron_layer(pf, len(pf.layers) + 1)
    # A bed that does not hold the layer: a clear error, not an out-of-bed move.
    with pytest.raises(GcodeError, match="outside the bed"):
        iron_layer(pf, 2, bed=(0, 0, 120, 210))
    with pytest.raises(GcodeError, match="Z limit"):
        iron_layer(pf, 2, bed=(0, 0, 250, 210, 0.5))


HAND = """; hand-written: G91 travel, firmware retraction, absolute E, an unknown macro and a fan change
G21
G90
M82
G92 E0
G1 Z0.3 F600
G1 X10 Y10 F6000
;LAYER_CHANGE
;Z:0.3
;HEIGHT:0.3
G1 X10 Y10 F6000
G11
G1 X30 Y10 E1.0 F1200
G1 X30 Y30 E2.0
G10
G91
G1 X-20 F6000
G90
G11
M106 S255
MY_MACRO A=1
G1 X10 Y10 E3.0 F900
G10
;LAYER_CHANGE
;Z:0.6
;HEIGHT:0.3
G1 Z0.6 F600
G11
G1 X30 Y10 E4.0 F1200
G1 X30 Y30 E5.0
G10
G1 X10 Y30 F6000
G11
G1 X10 Y10 E6.0 F1200
G10
M107
"""


def test_hand_written_firmware_retraction_and_g91():
    pf = index_bytes(HAND.encode())
    assert len(pf.layers) == 2
    res = iron_pass(pf, 1)
    assert "MY_MACRO" not in res.gcode and "M106" not in res.gcode
    assert "M106" in res.dropped and "MY_MACRO" in res.dropped
    check_pass(pf, 1, res.gcode)
    it = layer_states(pf, 1)[1][0][0].copy().run(res.gcode)
    # The layer ends retracted (G10) and so does the pass: every G11 it sends is matched by a G10.
    assert it.fw and it.fw_events and it.fw_events.count("G10") == it.fw_events.count("G11")
    assert it.fw_events[0] == "G11"   # it starts from the retracted state the layer left


def m486_file() -> bytes:
    """Two objects labelled with M486 (Marlin / Prusa firmware cancel-object), two layers."""
    out = ["; hand-written M486 file", "G90", "M83", "M486 T2", "G1 Z0.2 F600", "G1 X10 Y10 F6000"]
    for n, z in ((1, 0.2), (2, 0.4)):
        out += [";LAYER_CHANGE", f";Z:{z}", ";HEIGHT:0.2", f"G1 Z{z} F600"]
        for oid, name, x0 in ((0, "left", 10), (1, "right", 40)):
            out += [f'M486 S{oid} A"{name}"' if n == 1 else f"M486 S{oid}", "G1 E-0.8 F2400", f"G1 X{x0} Y10 F6000",
                    "G1 E0.8 F2400", f"G1 X{x0 + 20} Y10 E0.9 F1200", f"G1 X{x0 + 20} Y30 E0.9",
                    f"G1 X{x0} Y30 E0.9", f"G1 X{x0} Y10 E0.9", "M486 S-1"]
    out += ["G1 E-0.8 F2400", "G1 Z10 F600", "M84"]
    return ("\n".join(out) + "\n").encode()


def test_m486_objects_by_name_or_id():
    pf = index_bytes(m486_file())
    assert len(pf.layers) == 2
    full = iron_pass(pf, 2)
    for excl in (["right"], ["1"], ["RIGHT"]):
        res = iron_pass(pf, 2, excluded=excl)
        assert res.extrusion_mm == pytest.approx(full.extrusion_mm / 2, rel=1e-6)
        it = check_pass(pf, 2, res.gcode, excluded_moves=lambda m: m.end[0] >= 40 - 1e-9)
        assert all(m.end[0] <= 30 + 1e-9 for m in it if m.kind == "extrude")


def test_cura_mesh_labels(corpus):
    pf = index_file(str(corpus("cura4100_cancel.gcode")))
    n = 3
    text = pf.layer_text(n).decode()
    meshes = {l[len(";MESH:"):] for l in text.splitlines() if l.startswith(";MESH:")} - {"NONMESH"}
    assert len(meshes) >= 2
    victim = sorted(meshes)[0]
    full, res = iron_pass(pf, n), iron_pass(pf, n, excluded=[victim])
    assert res.skipped_objects and 0 < res.extrusion_mm < full.extrusion_mm


def test_cli_iron(bundled_bellow, capsys, tmp_path):
    import json

    from clp_klipper.cli import main

    path = str(bundled_bellow(0.2))
    assert main(["iron", path, "--layer", "4"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("; clp iron layer 4") and "\nG1 X" in out
    assert main(["iron", path, "--layer", "4", "--json", "--points", "120,100;130,105", "--margin", "2"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["summary"]["local"] and d["summary"]["moves"] > 0 and d["gcode"].startswith("; clp iron layer 4")
    for argv, msg in ((["--layer", "0"], "no layer 0"), (["--layer", "4", "--flow", "1.5"], "--flow"),
                      (["--layer", "4", "--speed", "0"], "--speed"), (["--layer", "4", "--points", "1;2"], "--points"),
                      (["--layer", "4", "--bed", "0,0,100"], "--bed")):
        assert main(["iron", path] + argv) == 1
        err = capsys.readouterr().err.strip()
        assert msg in err and len(err.splitlines()) == 1
    assert main(["iron", str(tmp_path / "missing.gcode"), "--layer", "1"]) == 1
    assert "no such file" in capsys.readouterr().err
