"""The layer model on real slicer G-code, checked against the slicers' own markers.

A small, slow, line-by-line reference reader below (written independently of the
vectorised index) supplies the facts: layer starts and Z from each slicer's markers,
extrusion per layer, and the endpoints of the moves typed as external perimeter.
"""
from __future__ import annotations

import re

import numpy as np
import pytest

from clp_klipper.gcode.index import index_file
from clp_klipper.gcode.moves import EXTRUDE, layer_moves

from conftest import CORPUS_FILES

LAYER_MARK = {
    "prusaslicer": (r"^;LAYER_CHANGE\s*$", r"^;Z:([-\d.]+)"),
    "orca": (r"^;LAYER_CHANGE\s*$", r"^;Z:([-\d.]+)"),
    "bambu": (r"^; CHANGE_LAYER\s*$", r"^; Z_HEIGHT: ([-\d.]+)"),
    "cura": (r"^;LAYER:-?\d+", r"^;Z:([-\d.]+)"),
    "simplify3d": (r"^; layer -?\d+, Z = ([-\d.]+)", None),
}
OUTER = {"external perimeter", "outer wall", "wall-outer", "outer perimeter"}
FEATURE = re.compile(r"^;\s?(?:TYPE:|FEATURE: |feature )(.*)$")


def reference(path, dialect):
    """Per marker layer: z (marker or first extrusion), extrusion, outer endpoints, all extrusion endpoints."""
    lay_re, z_re = (re.compile(p) if p else None for p in LAYER_MARK[dialect])
    abs_e, abs_xyz = True, True
    pos = {"X": None, "Y": None, "Z": None, "E": 0.0}
    layers = []
    feature = None
    for raw in open(path, encoding="latin-1"):
        line = raw.rstrip("\n")
        if lay_re.match(line):
            m = lay_re.match(line)
            z = float(m.group(1)) if m.groups() else None
            layers.append({"z": z, "extr": 0.0, "outer": [], "pts": [], "starts": [], "first_ext_z": None})
            continue
        if z_re and layers and layers[-1]["z"] is None:
            m = z_re.match(line)
            if m:
                layers[-1]["z"] = float(m.group(1))
        m = FEATURE.match(line)
        if m:
            feature = m.group(1).strip().lower()
            continue
        code = line.split(";", 1)[0].strip()
        if not code:
            continue
        words = code.split()
        cmd = words[0].upper()
        if cmd in ("M82", "M83"):
            abs_e = cmd == "M82"
        elif cmd in ("G90", "G91"):
            abs_xyz = abs_e = cmd == "G90"
        elif cmd == "G92":
            for w in words[1:]:
                if w[0].upper() in pos:
                    pos[w[0].upper()] = float(w[1:] or 0)
        elif cmd in ("G0", "G1", "G2", "G3"):
            vals = {w[0].upper(): float(w[1:]) for w in words[1:] if w[0].upper() in "XYZE" and len(w) > 1}
            start = (pos["X"], pos["Y"])
            de = 0.0
            for ax in "XYZ":
                if ax in vals:
                    pos[ax] = vals[ax] if abs_xyz or pos[ax] is None else pos[ax] + vals[ax]
            if "E" in vals:
                de = vals["E"] - pos["E"] if abs_e else vals["E"]
                pos["E"] = vals["E"] if abs_e else pos["E"] + vals["E"]
            moved = (pos["X"], pos["Y"]) != start or cmd in ("G2", "G3")
            if layers and de > 0 and moved:
                L = layers[-1]
                L["extr"] += de
                L["pts"].append((pos["X"], pos["Y"]))
                if start[0] is not None:
                    L["starts"].append(start)
                if L["first_ext_z"] is None:
                    L["first_ext_z"] = pos["Z"]
                if feature in OUTER:
                    L["outer"].append((pos["X"], pos["Y"]))
    for L in layers:
        if L["z"] is None:
            L["z"] = L["first_ext_z"]
    return [L for L in layers if L["extr"] > 0]


def check_against_reference(pf, ref, arcs: bool):
    assert len(pf.layers) == len(ref), "layer count differs from the slicer's markers"
    for lay, r in zip(pf.layers, ref):
        assert lay.z == pytest.approx(r["z"], abs=1e-4), f"layer {lay.index} z"
        assert lay.extrusion_mm == pytest.approx(r["extr"], rel=1e-4, abs=1e-4), f"layer {lay.index} extrusion"
        pts = np.array(r["pts"])
        xmin, ymin, xmax, ymax = lay.bbox
        assert xmin <= pts[:, 0].min() + 1e-3 and pts[:, 0].max() <= xmax + 1e-3
        assert ymin <= pts[:, 1].min() + 1e-3 and pts[:, 1].max() <= ymax + 1e-3
        if not r["outer"]:
            continue
        assert lay.loops, f"layer {lay.index}: outer perimeters in the file, no loops"
        loop_pts = np.vstack([lp.points for lp in lay.loops])
        for lp in lay.loops:
            assert lp.closed, f"layer {lay.index}: open loop"
            assert len(lp.points) >= 3
            p = lp.points
            assert np.all(p[:, 0] >= xmin - 0.05) and np.all(p[:, 0] <= xmax + 0.05)
            assert np.all(p[:, 1] >= ymin - 0.05) and np.all(p[:, 1] <= ymax + 0.05)
            if lp.object is not None:
                assert lp.object in pf.objects
        # every endpoint of the slicer's outer-perimeter moves is on a loop
        outer = np.array(r["outer"])
        d = np.min(np.hypot(outer[:, None, 0] - loop_pts[None, :, 0], outer[:, None, 1] - loop_pts[None, :, 1]), axis=1)
        assert d.max() < 2e-3, f"layer {lay.index}: an outer-perimeter point is on no loop"
        if not arcs:
            # and every loop vertex is an extrusion endpoint of that layer (the loops lie on the object)
            allp = np.array(r["pts"] + r["starts"])
            d2 = np.min(np.hypot(loop_pts[:, None, 0] - allp[None, :, 0], loop_pts[:, None, 1] - allp[None, :, 1]), axis=1)
            assert np.all(d2 < 2e-3), f"layer {lay.index}: loop points off the toolpath"


@pytest.mark.parametrize("name", CORPUS_FILES)
def test_corpus_file_matches_slicer_markers(corpus, name):
    pf = index_file(corpus(name))
    assert pf.dialect in LAYER_MARK, pf.dialect
    assert pf.slicer != "unknown"
    ref = reference(corpus(name), pf.dialect)
    check_against_reference(pf, ref, arcs=pf.uses_arcs)
    # the header's own count where the slicer writes one
    head = open(corpus(name), encoding="latin-1").read(4000)
    m = re.search(r"; total layer number: (\d+)", head)
    if m:
        assert len(pf.layers) == int(m.group(1))
    # layers tile the file: contiguous ranges, byte offsets read back the lines
    for a, b in zip(pf.layers, pf.layers[1:]):
        assert b.line_start == a.line_end + 1 and b.byte_start == a.byte_end
    lay = pf.layers[len(pf.layers) // 2]
    text = pf.layer_text(lay.index)
    assert text.count(b"\n") == lay.line_end - lay.line_start + 1
    assert pf.total_time_s > sum(L.time_s for L in pf.layers) * 0.99
    # the time model against the slicer's own estimate, where the file states one
    est = _stated_time(open(corpus(name), encoding="latin-1").read())
    if est:
        assert pf.total_time_s == pytest.approx(est, rel=0.15)


def _stated_time(text: str) -> float | None:
    m = re.search(r"estimated printing time \(normal mode\) = (?:(\d+)d )?(?:(\d+)h )?(?:(\d+)m )?(\d+)s", text)
    if m:
        d, h, mi, s = (int(v) if v else 0 for v in m.groups())
        return d * 86400 + h * 3600 + mi * 60 + s
    m = re.search(r"^;TIME:(\d+)", text, re.M)
    if m:
        return float(m.group(1))
    m = re.search(r"Build time: (\d+) hours? (\d+) minutes?", text)
    if m:
        return int(m.group(1)) * 3600 + int(m.group(2)) * 60
    return None


@pytest.mark.parametrize("height", [0.1, 0.2, 0.3])
def test_bundled_bellows(bundled_bellow, height):
    pf = index_file(bundled_bellow(height))
    assert pf.slicer.startswith("PrusaSlicer") and pf.e_mode == "relative"
    check_against_reference(pf, reference(bundled_bellow(height), "prusaslicer"), arcs=False)
    assert all(L.height == pytest.approx(height) for L in pf.layers)
    assert pf.line_width == pytest.approx(0.45, abs=0.01)


def test_overhang_layers_keep_closed_outer_loops(bundled_bellow):
    path = bundled_bellow(0.2)
    pf = index_file(path)
    lines = open(path).read().splitlines()
    over = [i + 1 for i, t in enumerate(lines) if t.startswith(";TYPE:Overhang perimeter")]
    assert over, "the bellows have overhang pieces"
    hit = {L.index for L in pf.layers for ln in over if L.line_start <= ln <= L.line_end}
    for k in hit:
        L = pf.layer(k)
        assert L.loops and all(lp.closed for lp in L.loops)
        # a loop area is a real cross-section, not a sliver
        assert max(abs(lp.area) for lp in L.loops) > 10.0


def _prusa_estimate(path) -> float:
    head = open(path, encoding="latin-1").read()
    m = re.search(r"estimated printing time \(normal mode\) = (?:(\d+)h )?(?:(\d+)m )?(\d+)s", head)
    h, mi, s = (int(v) if v else 0 for v in m.groups())
    return h * 3600 + mi * 60 + s


@pytest.mark.slicer
@pytest.mark.parametrize("height", [0.1, 0.2, 0.3])
def test_fresh_slices_relative_and_absolute(slice_bellow, height):
    rel = slice_bellow(height, relative_e=True)
    ab = slice_bellow(height, relative_e=False)
    prel, pab = index_file(rel), index_file(ab)
    assert (prel.e_mode, pab.e_mode) == ("relative", "absolute")
    for pf, path in ((prel, rel), (pab, ab)):
        text = open(path).read()
        marks = [float(z) for z in re.findall(r"^;LAYER_CHANGE\n;Z:([-\d.]+)", text, re.M)]
        assert [L.z for L in pf.layers] == pytest.approx(marks, abs=1e-6)
        check_against_reference(pf, reference(path, "prusaslicer"), arcs=False)
        # the time model lands near the slicer's own estimate
        assert pf.total_time_s == pytest.approx(_prusa_estimate(path), rel=0.15)
    # same toolpath, same extrusion, whichever E mode
    assert [L.extrusion_mm for L in prel.layers] == pytest.approx([L.extrusion_mm for L in pab.layers], rel=1e-3, abs=1e-4)
    # absolute E: start_state.e is the coordinate the firmware holds before the layer
    lines = open(ab).read().splitlines()
    for L in pab.layers[1:6]:
        e = None
        for t in reversed(lines[: L.line_start - 1]):
            m = re.match(r"G1 .*E([-\d.]+)", t) or re.match(r"G92 E([-\d.]+)", t)
            if m:
                e = float(m.group(1))
                break
        assert L.start_state.e == pytest.approx(e, abs=1e-5)
        assert L.start_state.absolute_e and L.start_state.absolute_xyz and L.start_state.e_mode_declared
        assert L.start_state.f is not None and L.start_state.z is not None


def test_states_chain_and_match_the_file(bundled_bellow):
    pf = index_file(bundled_bellow(0.3))
    for a, b in zip(pf.layers, pf.layers[1:]):
        assert a.end_state == b.start_state
    L = pf.layer(5)
    assert not L.start_state.absolute_e and L.start_state.e_mode_declared
    # x/y at the layer start are the last position the file moved to
    lines = open(bundled_bellow(0.3)).read().splitlines()[: L.line_start - 1]
    last = next(t for t in reversed(lines) if re.match(r"G1 X", t))
    m = re.match(r"G1 X([-\d.]+) Y([-\d.]+)", last)
    assert (L.start_state.x, L.start_state.y) == pytest.approx((float(m.group(1)), float(m.group(2))), abs=1e-4)


@pytest.mark.parametrize("name", ["prusaslicer274_screw_arcs.gcode", "orcaslicer230b2.gcode", "cura591_k1max.gcode"])
def test_layer_moves_agree_with_the_index(corpus, name):
    pf = index_file(corpus(name))
    for L in (pf.layers[0], pf.layers[len(pf.layers) // 2], pf.layers[-1]):
        mv = layer_moves(pf, L)
        ext = mv.kind == EXTRUDE
        assert mv.e[ext].sum() == pytest.approx(L.extrusion_mm, rel=1e-5)
        assert np.all(mv.line >= L.line_start) and np.all(mv.line <= L.line_end)
        # moves chain: each starts where the previous ended
        assert np.allclose(mv.x0[1:], mv.x1[:-1], atol=1e-6, equal_nan=True)
        assert np.allclose(mv.y0[1:], mv.y1[:-1], atol=1e-6, equal_nan=True)
        xmin, ymin, xmax, ymax = L.bbox
        assert mv.x1[ext].min() >= xmin - 1e-3 and mv.x1[ext].max() <= xmax + 1e-3
        assert mv.y1[ext].min() >= ymin - 1e-3 and mv.y1[ext].max() <= ymax + 1e-3
        feats = set(mv.feature[ext])
        assert feats & OUTER
        if pf.objects:
            assert set(mv.object[ext]) - {None} <= set(pf.objects)
        # the outer loops are drawn by the outer-perimeter moves
        outer = np.isin(mv.feature, list(OUTER)) & ext
        lp = np.vstack([p.points for p in L.loops])
        d = np.min(np.hypot(mv.x1[outer][:, None] - lp[None, :, 0], mv.y1[outer][:, None] - lp[None, :, 1]), axis=1)
        assert d.max() < 1e-3


def test_arcs_linearised_on_their_circles(corpus):
    pf = index_file(corpus("prusaslicer274_screw_arcs.gcode"))
    assert pf.uses_arcs
    L = pf.layer(3)
    mv = layer_moves(pf, L)
    lines = pf.layer_text(3).decode().splitlines()
    n_arcs = 0
    for k, text in enumerate(lines):
        m = re.match(r"G([23]) .*I([-\d.]+) J([-\d.]+)", text)
        if not m:
            continue
        n_arcs += 1
        seg = np.flatnonzero(mv.line == L.line_start + k)
        assert len(seg) >= 1
        cx, cy = mv.x0[seg[0]] + float(m.group(2)), mv.y0[seg[0]] + float(m.group(3))
        r = np.hypot(float(m.group(2)), float(m.group(3)))
        assert np.allclose(np.hypot(mv.x1[seg] - cx, mv.y1[seg] - cy), r, atol=2e-3)
        assert np.all(np.hypot(mv.x1[seg] - mv.x0[seg], mv.y1[seg] - mv.y0[seg]) <= 0.5 + 1e-6)
        # the chords share the arc's E
        if "E" in text:
            e = float(re.search(r"E([-\d.]+)", text).group(1))
            assert mv.e[seg].sum() == pytest.approx(e, abs=1e-6)
    assert n_arcs > 10
    xmin, ymin, xmax, ymax = L.bbox
    ext = mv.kind == EXTRUDE
    assert xmin == pytest.approx(mv.x1[ext].min(), abs=0.01) and xmax == pytest.approx(mv.x1[ext].max(), abs=0.01)
    assert ymin == pytest.approx(mv.y1[ext].min(), abs=0.01) and ymax == pytest.approx(mv.y1[ext].max(), abs=0.01)


def test_objects_and_labels(corpus):
    pf = index_file(corpus("superslicer2356_cancel.gcode"))
    assert len(pf.objects) == 4
    assert all(len(L.objects) == 4 for L in pf.layers[:5])
    pf = index_file(corpus("orcaslicer230b2.gcode"))
    (name,) = pf.objects
    assert pf.objects[name].polygon is not None and pf.objects[name].center == (150.0, 150.0)
    assert pf.layers[0].objects == [name]
    assert all(lp.object == name for L in pf.layers for lp in L.loops)
    pf = index_file(corpus("cura4100_cancel.gcode"))
    assert set(pf.objects) == {"cylinder_2.stl", "cube_1.stl", "union_3.stl", "cube_1.stl(1)"}


@pytest.mark.parametrize("name", ["orcaslicer230b2.gcode", "cura591_k1max.gcode", "simplify3d412_dsf.gcode"])
def test_chunking_changes_nothing(corpus, monkeypatch, name):
    """The file is scanned in chunks with state carried across: tiny chunks give the same model."""
    from clp_klipper.gcode import index as ix

    data = open(corpus(name), "rb").read()
    ref = ix.index_bytes(data)
    monkeypatch.setattr(ix, "CHUNK_BYTES", 4096)
    pf = ix.index_bytes(data)
    assert [(L.line_start, L.line_end, L.z, L.extrusion_mm, L.bbox, L.objects) for L in pf.layers] == \
        [(L.line_start, L.line_end, L.z, L.extrusion_mm, L.bbox, L.objects) for L in ref.layers]
    assert [L.start_state for L in pf.layers] == [L.start_state for L in ref.layers]
    for a, b in zip(pf.layers, ref.layers):
        assert len(a.loops) == len(b.loops)
        for p, q in zip(a.loops, b.loops):
            assert np.array_equal(p.points, q.points)
    # junctions are not looked across a chunk boundary: the time moves a little
    assert pf.total_time_s == pytest.approx(ref.total_time_s, rel=0.01)


@pytest.mark.parametrize("name", ["cura591_k1max.gcode", "ideamaker514.gcode", "orcaslicer230b2.gcode",
                                  "simplify3d412_dsf.gcode", "bambustudio011002_k1max.gcode"])
def test_e_mode_guessed_when_the_declarations_are_removed(corpus, name):
    data = open(corpus(name), "rb").read()
    pf = index_file(corpus(name))
    bare = re.sub(rb"(?m)^(M82|M83|G90|G91)\b[^\n]*\n", b"", data)
    from clp_klipper.gcode.index import index_bytes

    pb = index_bytes(bare)
    assert pb.e_mode == pf.e_mode
    assert [L.extrusion_mm for L in pb.layers] == [L.extrusion_mm for L in pf.layers]
    assert any("M82/M83" in w for w in pb.warnings)


@pytest.mark.parametrize("name", ["prusaslicer274_screw_arcs.gcode", "cura591_k1max.gcode"])
def test_leading_zero_g_numbers_read_as_moves(corpus, name):
    """G00/G01/G02/G03 are G0..G3 (some post-processors write them): the same layers and loops."""
    from clp_klipper.gcode.index import index_bytes

    data = open(corpus(name), "rb").read()
    ref = index_bytes(data)
    zeros = re.sub(rb"(?m)^G([0-3]) ", rb"G0\1 ", data)
    assert zeros.count(b"\nG01 ") > 100
    pf = index_bytes(zeros)
    assert [(L.line_start, L.z, L.extrusion_mm, L.bbox, L.start_state) for L in pf.layers] == \
        [(L.line_start, L.z, L.extrusion_mm, L.bbox, L.start_state) for L in ref.layers]
    for a, b in zip(pf.layers, ref.layers):
        assert [lp.points.tolist() for lp in a.loops] == [lp.points.tolist() for lp in b.loops]
    # longer lines move the chunk boundaries, where junctions are not looked across
    assert pf.total_time_s == pytest.approx(ref.total_time_s, rel=0.01)
