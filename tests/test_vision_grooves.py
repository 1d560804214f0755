"""A layer under-extruded everywhere (vision/grooves.py): grooves along every line, where the layer
below shows in shadow, measured across the G-code's own lines. Real slicer G-code (the bellows),
rendered with the renderer's groove shading (render_layer(grooves=True))."""
from __future__ import annotations

import math

import numpy as np
import pytest

from clp_klipper.control.policy import Policy
from clp_klipper.control.steps import coverage_moves
from clp_klipper.gcode.index import index_file
from clp_klipper.gcode.moves import layer_moves
from clp_klipper.vision.camera import CameraModel
from clp_klipper.vision.detect import DetectSettings, detect
from clp_klipper.vision.pose import capture_pose
from clp_klipper.vision.render import Light, Strokes, render_layer

CAM = CameraModel.example()
LAYER = 79          # a solid bellows layer (perimeters and a patch of 45-degree infill)


@pytest.fixture(scope="module")
def layer(bundled_bellow):
    pf = index_file(bundled_bellow(0.2))
    lay = pf.layer(LAYER)
    return pf, lay, capture_pose(lay.bbox, lay.z, CAM), coverage_moves(pf, lay), layer_moves(pf, pf.layer(LAYER - 1))


def _frame(layer, f: float, colour: str):
    pf, lay, pose, cover, below = layer
    full = Strokes.of(cover)
    st = Strokes(full.x0, full.y0, full.x1, full.y1, full.e * f)     # the printer short of filament, not the G-code
    img, _ = render_layer(CAM, pose, lay.z, st, below=below, height=lay.height, colour=colour,
                          light=Light(gradient=0.3, vignetting=0.2, noise=2.0), seed=5, grooves=True)
    return img


@pytest.fixture(scope="module")
def frames(layer):
    return {(f, c): _frame(layer, f, c) for f in (1.0, 0.5) for c in ("white", "black")}


def _detect(layer, img, settings=None, lines=True):
    pf, lay, pose, cover, _ = layer
    return detect(img, lay.loops, lay.z, CAM, pose, settings, coverage=cover if lines else None, layer_height=lay.height)


@pytest.mark.parametrize("colour", ["white", "black"])
def test_a_half_extruded_layer_is_flagged_by_its_grooves(layer, frames, colour):
    # Per blob the detector sees this layer as an even texture (no hole, no gap: the glint
    # opening erases lines of 0.25 mm, the ring tests reject what is left); the grooves' depth
    # across the G-code's lines finds it, and its weight puts the layer over the policy's threshold.
    det = _detect(layer, frames[(0.5, colour)])
    u = det.underextrusion
    assert det.judged and u is not None and u.flagged, u
    assert u.depth >= u.cutoff + 0.05 and u.grooved_tiles >= u.tiles // 2 + 1
    assert det.count >= Policy().threshold
    assert u.weight == math.ceil(u.length_mm / DetectSettings().gap_unit_mm) and det.count == det.holes + sum(
        g.weight for g in det.gaps) + u.weight
    assert abs(u.width_mm - 0.45) < 0.05 and 0.35 < u.spacing_mm < u.width_mm   # what the G-code asks
    d = det.to_dict()["underextrusion"]
    assert d["flagged"] is True and d["weight"] == u.weight
    x0, y0, x1, y1 = layer[1].bbox
    assert x0 <= u.x_mm <= x1 and y0 <= u.y_mm <= y1


@pytest.mark.parametrize("colour", ["white", "black"])
def test_a_fully_extruded_layer_is_not(layer, frames, colour):
    det = _detect(layer, frames[(1.0, colour)])
    u = det.underextrusion
    assert det.judged and u is not None and not u.flagged and u.weight == 0
    assert u.depth <= u.cutoff - 0.05, u        # room below the cut-off
    assert det.count < Policy().threshold


def test_no_lines_no_groove_test(layer, frames):
    # Without the layer's moves there is nothing to measure across (the pore photos are judged
    # as a region): no finding, and the tally is the holes' and gaps' alone.
    det = _detect(layer, frames[(0.5, "white")], lines=False)
    assert det.underextrusion is None and "underextrusion" not in det.to_dict()
    assert det.count == det.holes + sum(g.weight for g in det.gaps)
    off = _detect(layer, frames[(0.5, "white")], DetectSettings(groove_depth=0))
    assert off.underextrusion is None


def test_weight_follows_gap_unit(layer, frames):
    a = _detect(layer, frames[(0.5, "white")]).underextrusion
    b = _detect(layer, frames[(0.5, "white")], DetectSettings(gap_unit_mm=4.0)).underextrusion
    assert a.length_mm == pytest.approx(b.length_mm) and b.weight == math.ceil(b.length_mm / 4.0) < a.weight


def test_groove_depth_limits():
    with pytest.raises(ValueError, match="groove_depth"):
        DetectSettings(groove_depth=1.0)
    with pytest.raises(ValueError, match="groove_depth"):
        DetectSettings(groove_depth=-0.1)


def test_unresolved_lines_are_not_measured(layer):
    # A line spacing under MIN_SPACING_PX cannot show a groove: no finding rather than a guess
    # (the real first-layer photo, at 5.6 px/mm, has 2.3 px per spacing).
    from dataclasses import replace

    from clp_klipper.vision.grooves import MIN_SPACING_PX, groove_depth
    from clp_klipper.vision.segment import segment

    pf, lay, pose, cover, _ = layer
    seg = segment(lay.loops, lay.z, CAM, pose)
    look = np.full(seg.mask.shape, 128, np.uint8)
    s = DetectSettings()
    assert groove_depth(look, seg, cover, CAM, pose, lay.z, s, layer_height=lay.height) is not None
    coarse = replace(seg, px_per_mm=0.99 * MIN_SPACING_PX / 0.407)
    assert groove_depth(look, coarse, cover, CAM, pose, lay.z, s, layer_height=lay.height) is None


def test_the_finding_reaches_the_decision_and_the_report(layer, frames):
    # The controller lists the finding with the defects (kind "underextrusion", its weight in
    # the tally), the correction irons the whole layer (no spot to patch, even under `local`),
    # a layer seen in several views keeps its worst view's finding once, and the report's
    # tally cell adds the grooves' weight.
    from clp_klipper.control import correction
    from clp_klipper.control.controller import steps_vision_extras
    from clp_klipper.report.reading import LayerRow
    from clp_klipper.report.sections import tally_cell
    from clp_klipper.vision.pose import CapturePlan, CaptureView, merge_tiles

    det = _detect(layer, frames[(0.5, "white")])
    ex = steps_vision_extras(det)
    assert ex["underextrusion"]["flagged"] and ex["underextrusion"]["weight"] == det.underextrusion.weight
    u = ex["underextrusion"]
    d = det.underextrusion.as_defect()
    assert d["kind"] == "underextrusion" and d["weight"] == u["weight"] > 0
    reg = {"ok": True, "shift_mm": 0.01, "deg": 0.0, "scale": 1.0}
    for mode in ("auto", "local"):
        info = correction.precheck(Policy(correction=mode), [d], reg, (u["x_mm"], u["y_mm"]), 0.45)
        assert info["mode"] == "whole" and "under-extruded" in info["why"], info
    assert not correction.closes(d, 0.1, Policy(), 0.45)

    row = LayerRow(index=LAYER, z=layer[1].z, judged=True, before=1, after=None, passes=0, corrected=False,
                   escalated=False, frames=[], durations={}, added_s=0.0, defects=[[]], holes=det.holes, gaps=[[]],
                   tally=det.count, grooves=u)
    cell = tally_cell(row, 3)
    assert f"{det.holes} + 0 + {u['weight']} = {det.count}" in cell and "under-extruded" in cell

    pf, lay, pose, cover, _ = layer
    x0, y0, x1, y1 = lay.bbox
    xm = (x0 + x1) / 2
    plan = CapturePlan([CaptureView(pose, (x0, y0, xm, y1)), CaptureView(pose, (xm, y0, x1, y1))], lay.bbox, lay.z, 1.0)
    clean = _detect(layer, frames[(1.0, "white")])
    both = merge_tiles(plan, [clean, det])
    assert both.underextrusion is det.underextrusion
    assert both.count == both.holes + sum(g.weight for g in both.gaps) + det.underextrusion.weight


def test_a_large_layer_is_judged_on_a_lattice_of_its_tiles(layer, frames, monkeypatch):
    # More profiles than MAX_PROFILES: every m-th tile is judged, each still at full density (a
    # coarser step would leave no tile its TILE_MIN profiles); the depth stays the layer's and the
    # grooves' length is scaled back to the whole layer.
    import clp_klipper.vision.grooves as grooves

    full = _detect(layer, frames[(0.5, "white")]).underextrusion
    monkeypatch.setattr(grooves, "MAX_PROFILES", 1000)     # the layer has ~2000
    part = _detect(layer, frames[(0.5, "white")]).underextrusion
    assert part is not None and part.flagged and 3 <= part.tiles < full.tiles
    assert abs(part.depth - full.depth) < 0.05
    assert 0.5 * full.length_mm < part.length_mm < 2.0 * full.length_mm


# ---- a photo without G-code: the lines read off the photo's own spectrum ---------------------
@pytest.mark.parametrize("colour", ["white", "black"])
def test_a_photo_without_gcode_is_judged_on_its_own_lines(colour):
    """A rendered 45-degree raster block cut out as a photo without G-code (bench: underextrusion_photo)."""
    from clp_klipper.bench.vision import raster_photo
    from clp_klipper.vision.grooves import photo_lines
    from clp_klipper.vision.photo import frame_region, photo_camera, region_loops

    depth = {}
    for f in (1.0, 0.5):
        ph, ppm = raster_photo(f, colour)
        h, w = ph.shape[:2]
        lines = photo_lines(ph, np.full((h, w), 255, np.uint8), ppm)
        assert lines is not None and abs(lines.pitch_mm - 0.44) < 0.03, lines
        a = abs((lines.angle_deg - 45.0 + 90.0) % 180.0 - 90.0)
        assert a < 3.0, lines                                         # the infill's direction
        cam, pose, z = photo_camera(w, h, ppm)
        det = detect(ph, region_loops(frame_region((w, h)), (w, h), ppm), z, cam, pose, register=False, lines=lines.strokes)
        depth[f] = det.underextrusion
        nolines = detect(ph, region_loops(frame_region((w, h)), (w, h), ppm), z, cam, pose, register=False)
        assert nolines.underextrusion is None
    assert depth[0.5].flagged and depth[0.5].depth >= 0.30, depth[0.5]
    assert not depth[1.0].flagged and depth[1.0].depth <= 0.21, depth[1.0]


def test_photo_lines_need_a_period(rng=np.random.default_rng(4)):
    """No line structure (noise, an even gray, lines too fine for the scale): no lines, no test."""
    from clp_klipper.vision.grooves import photo_lines

    m = np.full((400, 400), 255, np.uint8)
    noise = rng.integers(90, 170, (400, 400, 3), dtype=np.uint8)
    assert photo_lines(noise, m, 25.0) is None
    assert photo_lines(np.full((400, 400, 3), 128, np.uint8), m, 25.0) is None
    assert photo_lines(noise, m, 6.0) is None                        # 0.3 mm at 6 px/mm: under MIN_SPACING_PX
