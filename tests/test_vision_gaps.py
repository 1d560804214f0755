"""Thin gaps between lines (the renderer's `seam`) are found as gaps, sized by length and width,
weighted in the layer's tally; the ridges between well-fused lines are not gaps."""
from __future__ import annotations

import math

import numpy as np
import pytest

from clp_klipper.bench.vision import bellows_file
from clp_klipper.gcode.moves import layer_moves
from clp_klipper.vision.camera import CameraModel
from clp_klipper.vision.detect import DetectSettings, detect
from clp_klipper.vision.pose import capture_pose
from clp_klipper.vision.render import DefectSpec, Light, render_layer

CAM = CameraModel.example()


@pytest.fixture(scope="module")
def pf():
    return bellows_file(0.2)


def _infill_seam(pf, idx, length, width, t=0.5):
    mv = layer_moves(pf, pf.layer(idx))
    L = np.hypot(mv.x1 - mv.x0, mv.y1 - mv.y0)
    ok = (mv.e > 0) & (L > length + 1.5) & np.array(["infill" in str(f) for f in mv.feature], bool)
    k = int(np.nonzero(ok)[0][len(np.nonzero(ok)[0]) // 2])
    ux, uy = (mv.x1[k] - mv.x0[k]) / L[k], (mv.y1[k] - mv.y0[k]) / L[k]
    cx, cy = mv.x0[k] + t * (mv.x1[k] - mv.x0[k]) - uy * 0.225, mv.y0[k] + t * (mv.y1[k] - mv.y0[k]) + ux * 0.225
    return DefectSpec(float(cx), float(cy), length, "seam", angle_deg=math.degrees(math.atan2(uy, ux)), width_mm=width), mv


def _render(pf, idx, specs, colour="white", seed=1, light=None):
    lay = pf.layer(idx)
    pose = capture_pose(lay.bbox, lay.z, CAM)
    img, truth = render_layer(CAM, pose, lay.z, layer_moves(pf, lay), below=layer_moves(pf, pf.layer(idx - 1)),
                              height=lay.height, defects=specs, colour=colour, seed=seed, light=light or Light())
    return lay, pose, img, truth


@pytest.mark.parametrize("length,width,colour", [(5.0, 0.15, "white"), (2.0, 0.12, "red"), (3.5, 0.22, "natural")])
def test_a_seam_is_one_gap_sized_by_length_and_width(pf, length, width, colour):
    spec, mv = _infill_seam(pf, 120, length, width)
    lay, pose, img, _ = _render(pf, 120, [spec], colour=colour, seed=3)
    det = detect(img, lay.loops, lay.z, CAM, pose, coverage=mv, layer_height=lay.height)
    assert det.judged
    near = [g for g in det.gaps if math.hypot(g.x_mm - spec.x_mm, g.y_mm - spec.y_mm) < max(1.0, 0.6 * length)]
    assert len(near) == 1, det.to_dict()["gaps"]
    g = near[0]
    assert abs(g.length_mm - length) < 0.6 and abs(g.width_mm - width) < 0.12, g.to_dict()
    ang = abs((g.angle_deg - spec.angle_deg) % 180.0)
    assert min(ang, 180 - ang) < 10
    assert g.weight == math.ceil(g.length_mm / DetectSettings().gap_unit_mm)
    assert det.count == det.holes + sum(x.weight for x in det.gaps)
    assert not [d for d in det.defects if math.hypot(d.x_mm - spec.x_mm, d.y_mm - spec.y_mm) < 1.0]   # not also a hole


@pytest.mark.parametrize("colour", ["white", "black", "grey", "natural"])
def test_ridges_between_well_fused_lines_are_not_gaps(pf, colour):
    lay, pose, img, _ = _render(pf, 120, [], colour=colour, seed=8, light=Light(gradient=0.4, vignetting=0.35, noise=3.0))
    det = detect(img, lay.loops, lay.z, CAM, pose, coverage=layer_moves(pf, lay), layer_height=lay.height)
    assert det.judged and det.gaps == [] and det.count == 0, det.to_dict()


def test_gaps_can_be_turned_off(pf):
    spec, mv = _infill_seam(pf, 120, 4.0, 0.15)
    lay, pose, img, _ = _render(pf, 120, [spec], seed=5)
    det = detect(img, lay.loops, lay.z, CAM, pose, DetectSettings(gaps=False))
    assert det.gaps == []
