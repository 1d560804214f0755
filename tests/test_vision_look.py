"""The normal look learned per print: from clean layers only, used once ready, and the
learned cut-off still finds the defects of later layers."""
from __future__ import annotations

import pytest

from clp_klipper.bench.vision import bellows_file, match
from clp_klipper.gcode.moves import layer_moves
from clp_klipper.vision.camera import CameraModel
from clp_klipper.vision.detect import DetectSettings, detect
from clp_klipper.vision.look import NormalLook
from clp_klipper.vision.pose import capture_pose
from clp_klipper.vision.render import Light, render_layer

CAM = CameraModel.example()
LIGHT = Light(gain=0.8, gradient=0.3, vignetting=0.3, noise=2.5, blur_px=1.2)


@pytest.fixture(scope="module")
def pf():
    return bellows_file(0.2)


def _judge(pf, idx, defects, settings=None, seed=0, colour="green"):
    lay = pf.layer(idx)
    pose = capture_pose(lay.bbox, lay.z, CAM)
    img, truth = render_layer(CAM, pose, lay.z, layer_moves(pf, lay), below=layer_moves(pf, pf.layer(idx - 1)),
                              height=lay.height, defects=defects, colour=colour, light=LIGHT, seed=seed)
    return detect(img, lay.loops, lay.z, CAM, pose, settings), truth


def test_learned_from_clean_layers_only_then_used(pf):
    look = NormalLook(min_layers=3)
    base = DetectSettings()
    dirty, _ = _judge(pf, 30, 4, seed=1)
    assert dirty.count > 0 and not look.update(dirty, 30)          # a layer with defects teaches nothing
    assert look.settings(base) is base and not look.ready
    tails = []
    for k, idx in enumerate((31, 32, 33)):
        det, _ = _judge(pf, idx, 0, seed=10 + k)
        assert det.judged and det.count == 0
        assert look.update(det, idx)
        tails.append(det.normal_look["layer_tail"])
    assert look.ready and look.to_dict()["from_layers"] == [31, 32, 33]
    s = look.settings(base)
    assert s.learned["tail"] == pytest.approx(sorted(tails)[1])
    det, truth = _judge(pf, 40, 4, settings=s, seed=7)
    assert det.normal_look["learned"] is True and det.normal_look["tail"] == pytest.approx(s.learned["tail"])
    tp, fp, fn, _ = match(list(det.defects) + list(det.gaps), truth["defects"])
    assert fn == 0 and fp == 0, (truth["defects"], det.to_dict()["defects"])


def test_fixed_mode_and_shadow_verdicts(pf):
    look = NormalLook(min_layers=1)
    det, _ = _judge(pf, 31, 0, seed=3)
    assert look.update(det, 31)
    assert look.settings(DetectSettings(mode="fixed")).learned is None   # the fixed threshold learns nothing
    det2, _ = _judge(pf, 32, 2, seed=4)
    assert look.update(det2, 32, clean=True)                          # shadow mode: under the threshold is clean
    assert look.to_dict()["layers"] == 2
