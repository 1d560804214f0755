"""Detection on rendered layers of the real bellows G-code (real OpenCV, the renderer as the camera)."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from clp_klipper.bench.vision import Tally, match
from clp_klipper.gcode.index import index_file
from clp_klipper.gcode.moves import layer_moves
from clp_klipper.vision.camera import CameraModel
from clp_klipper.vision.detect import DetectSettings, detect
from clp_klipper.vision.pose import capture_pose
from clp_klipper.vision.render import DefectSpec, Light, render_layer, synthetic_layer

CAM = CameraModel.example()
GRADIENT = Light(gain=0.9, gradient=0.5, gradient_deg=20.0, vignetting=0.3, noise=2.5, blur_px=1.3)


@pytest.fixture(scope="module")
def bellows(bundled_bellow):
    pf = index_file(bundled_bellow(0.2))
    cache = {}

    def frame(index, *, cam=CAM, **kw):
        lay = pf.layer(index)
        for i in (index, index - 1):
            if i not in cache:
                cache[i] = layer_moves(pf, pf.layer(i))
        pose = capture_pose(lay.bbox, lay.z, cam)
        img, truth = render_layer(cam, pose, lay.z, cache[index], below=cache[index - 1], height=lay.height,
                                  full_frame=False, **kw)
        return lay, pose, img, truth

    return frame


def _check(det, truth, tol_mm=0.3):
    assert det.judged, det.quality
    tally = Tally()
    tally.add(det, truth["defects"], truth["voids"])
    assert tally.fn == 0, f"missed {tally.fn} of {len(truth['defects'])}: truth {truth['defects']} found {[(d.x_mm, d.y_mm) for d in det.defects]}"
    assert tally.fp == 0, f"{tally.fp} false detections"
    assert max(tally.errors, default=0.0) <= tol_mm
    return tally


@pytest.mark.parametrize("colour,layer,seed", [("white", 60, 1), ("black", 40, 2), ("natural", 90, 3),
                                               ("blue", 25, 4), ("red", 75, 5)])
def test_auto_finds_every_defect_in_several_colours_under_a_light_gradient(bellows, colour, layer, seed):
    lay, pose, img, truth = bellows(layer, defects=5, defect_size=(0.4, 4.0), colour=colour, light=GRADIENT, seed=seed)
    assert len(truth["defects"]) >= 3
    det = detect(img, lay.loops, lay.z, CAM, pose)
    _check(det, truth)


@pytest.mark.parametrize("colour", ["white", "black", "natural"])
def test_one_nozzle_wide_holes_found(bellows, colour):
    lay, pose, img, truth = bellows(100, defects=4, defect_size=(0.4, 0.4), colour=colour, light=GRADIENT, seed=11)
    assert len(truth["defects"]) == 4 and all(t["size_mm"] == pytest.approx(0.4) for t in truth["defects"])
    _check(detect(img, lay.loops, lay.z, CAM, pose), truth)


@pytest.mark.parametrize("colour,layer", [("white", 30), ("black", 70), ("natural", 110), ("yellow", 50)])
def test_clean_layers_have_no_defects(bellows, colour, layer):
    lay, pose, img, truth = bellows(layer, defects=0, colour=colour, light=GRADIENT, seed=7)
    det = detect(img, lay.loops, lay.z, CAM, pose)
    assert det.judged and det.count is not None
    tally = _check(det, truth)
    assert tally.tp == 0                              # anything found is one of the toolpath's own voids


def test_fixed_threshold_works_on_white_and_fails_on_black(bellows):
    """The paper's fixed threshold: fine for its light filament, blind on black (its stated limit)."""
    fixed = DetectSettings(mode="fixed")
    lay, pose, img, truth = bellows(60, defects=4, defect_size=(0.6, 3.0), colour="white", light=Light(), seed=21)
    _check(detect(img, lay.loops, lay.z, CAM, pose, fixed), truth)
    lay, pose, img, truth = bellows(60, defects=4, defect_size=(0.6, 3.0), colour="black", light=Light(), seed=21)
    det = detect(img, lay.loops, lay.z, CAM, pose, fixed)
    tp, fp, fn, _ = match(det.defects, truth["defects"])
    assert tp == 0 and fp == 0                        # the whole black layer is "dark": one huge region, filtered out
    _check(detect(img, lay.loops, lay.z, CAM, pose), truth)   # auto sees them


def test_paper_preset_drops_holes_wider_than_its_pixel_area(bellows):
    # put a 2 mm hole where the default run finds room: take the renderer's own random placement
    _, _, _, t2 = bellows(60, defects=1, defect_size=(2.0, 2.0), colour="white", light=Light(), seed=3)
    spec = DefectSpec(t2["defects"][0]["x_mm"], t2["defects"][0]["y_mm"], 2.0)
    lay, pose, img, truth = bellows(60, defects=[spec], colour="white", light=Light(), seed=3)
    paper = detect(img, lay.loops, lay.z, CAM, pose, DetectSettings.preset("paper"))
    ours = detect(img, lay.loops, lay.z, CAM, pose)
    assert match(ours.defects, truth["defects"])[0] == 1
    assert match(paper.defects, truth["defects"])[0] == 0       # 2 mm hole = ~4000 px > the 300 px "area"
    s = DetectSettings()
    lo, hi = s.area_px(35.8)
    assert lo == pytest.approx(math.pi / 4 * 0.2 ** 2 * 35.8 ** 2)
    assert hi == pytest.approx(math.pi / 4 * 8.0 ** 2 * 35.8 ** 2)
    assert DetectSettings.preset("paper").area_px(35.8) == (15.0, 300.0)


def test_tilted_and_distorted_camera(bellows):
    cam = CameraModel(CAM.image_size, CAM.camera_matrix, np.array([-0.1, 0.03, 0.0005, 0.0, 0.0]),
                      CameraModel.example(tilt_deg=10.0).T_camera_nozzle)
    lay, pose, img, truth = bellows(80, cam=cam, defects=4, defect_size=(0.5, 3.0), colour="green", light=GRADIENT, seed=9)
    det = detect(img, lay.loops, lay.z, cam, pose)
    _check(det, truth)
    # the same frame judged with the wrong (undistorted, untilted) model misplaces the layer
    wrong = detect(img, lay.loops, lay.z, CAM, pose)
    assert not wrong.judged or match(wrong.defects, truth["defects"])[0] < len(truth["defects"]) or \
        max(match(wrong.defects, truth["defects"])[3], default=0) > 0.3


def test_excluded_object_is_left_out():
    loops, strokes = synthetic_layer([((95, 95, 110, 112), [], "a"), ((114, 95, 130, 112), [], "b")])
    z = 3.0
    pose = capture_pose((95, 95, 130, 112), z, CAM)
    defects = [DefectSpec(102.0, 103.0, 1.5), DefectSpec(122.0, 103.0, 1.5)]
    img, truth = render_layer(CAM, pose, z, strokes, defects=defects, seed=1)
    both = detect(img, loops, z, CAM, pose)
    assert both.count == 2
    only_a = detect(img, loops, z, CAM, pose, excluded={"b"})
    assert only_a.count == 1 and abs(only_a.defects[0].x_mm - 102.0) < 0.3


def test_defect_records_are_consistent(bellows):
    lay, pose, img, truth = bellows(60, defects=3, defect_size=(1.0, 3.0), seed=13)
    det = detect(img, lay.loops, lay.z, CAM, pose)
    for d in det.defects:
        x, y, w, h = d.bbox_px
        assert x <= d.centroid_px[0] <= x + w and y <= d.centroid_px[1] <= y + h
        assert d.bbox_mm[0] <= d.x_mm <= d.bbox_mm[2] and d.bbox_mm[1] <= d.y_mm <= d.bbox_mm[3]
        assert d.area_mm2 == pytest.approx(d.area_px / 35.8 ** 2, rel=0.02)
    out = det.to_dict()
    assert {"count", "defects", "threshold", "quality", "elapsed_ms"} <= set(out)
    assert {"x_mm", "y_mm", "area_mm2", "area_px", "centroid_px"} <= set(out["defects"][0])


# ---- frames that cannot be judged --------------------------------------------------------
@pytest.fixture(scope="module")
def good(bellows):
    return bellows(60, defects=2, colour="white", seed=5)


def _verdict(img, good_frame, settings=None):
    lay, pose, _, _ = good_frame
    return detect(img, lay.loops, lay.z, CAM, pose, settings)


def test_good_frame_is_judged(good):
    det = _verdict(good[2], good)
    assert det.judged and det.quality == "ok" and det.count is not None


@pytest.mark.parametrize("kind,word", [("none", "no frame"), ("small", "wrong frame size"), ("black", "black"),
                                       ("white", "overexposed"), ("blurred", "blurred"), ("flat", "flat"),
                                       ("gray16", "8-bit"), ("rgba", "channels")])
def test_bad_frames_cannot_be_judged(good, kind, word):
    img = good[2]
    bad = {
        "none": None,
        "small": cv2.resize(img, (1920, 1080)),
        "black": (img // 40),
        "white": cv2.convertScaleAbs(img, alpha=3.0, beta=60),
        "blurred": cv2.GaussianBlur(img, (0, 0), 7.0),
        "flat": np.full_like(img, 128),
        "gray16": img.astype(np.uint16),
        "rgba": cv2.cvtColor(img, cv2.COLOR_BGR2BGRA),
    }[kind]
    det = _verdict(bad, good)
    assert not det.judged and det.count is None       # never "no defects"
    assert word in det.quality


def test_layer_out_of_view_cannot_be_judged(good):
    lay, pose, img, _ = good
    det = detect(img, lay.loops, lay.z, CAM, (pose[0] + 80, pose[1], pose[2]))
    assert not det.judged and "not in view" in det.quality


def test_settings_are_checked():
    with pytest.raises(ValueError):
        DetectSettings(mode="magic")
    with pytest.raises(ValueError):
        DetectSettings(min_defect_mm=5, max_defect_mm=1)
    with pytest.raises(ValueError):
        DetectSettings(threshold=300)
    with pytest.raises(ValueError):
        DetectSettings.preset("nope")
    assert DetectSettings(nozzle_mm=0.6).defect_mm == pytest.approx((0.3, 12.0))


@pytest.mark.parametrize("colour", ["natural", "black"])
def test_large_hole_is_one_defect(bellows, colour):
    """A hole wider than the background window must not become its own background (only
    its rim would read dark): one defect, at its centre."""
    _, _, _, t0 = bellows(87, defects=1, defect_size=(4.5, 4.5), seed=2230)
    spec = DefectSpec(t0["defects"][0]["x_mm"], t0["defects"][0]["y_mm"], 4.5)
    lay, pose, img, truth = bellows(87, defects=[spec], colour=colour, light=GRADIENT, seed=2230)
    det = detect(img, lay.loops, lay.z, CAM, pose)
    tally = _check(det, truth, tol_mm=0.3)
    assert tally.tp == 1
    big = [d for d in det.defects if d.size_mm > 2.0]
    assert len(big) == 1 and big[0].size_mm == pytest.approx(4.5, rel=0.15)


def test_mild_blur_is_still_judged(bellows):
    lay, pose, img, truth = bellows(60, defects=3, defect_size=(0.5, 2.0), colour="white",
                                    light=Light(blur_px=3.0), seed=17)
    _check(detect(img, lay.loops, lay.z, CAM, pose), truth)


def test_sparse_infill_layer_judged_on_its_extrusion_with_coverage(bellows, bundled_bellow):
    """Layer 5 has sparse infill: the outline alone (the paper) counts the open gaps between
    infill lines; with the layer's own moves as coverage only the injected defects remain."""
    pf = index_file(bundled_bellow(0.2))
    mv = layer_moves(pf, pf.layer(5))
    lay, pose, img, truth = bellows(5, defects=3, defect_size=(0.5, 1.5), colour="white", light=GRADIENT, seed=31)
    plain = detect(img, lay.loops, lay.z, CAM, pose)
    # the paper's mask: the open gaps between infill lines count (as long gaps along the lines)
    assert plain.count >= len(truth["defects"]) + 2, plain.to_dict()
    cov = detect(img, lay.loops, lay.z, CAM, pose, coverage=mv, layer_height=lay.height)
    _check(cov, truth)


def test_thinned_line_is_one_defect(bellows):
    _, _, _, t0 = bellows(60, defects=1, defect_size=(3.0, 3.0), seed=41)
    spec = DefectSpec(t0["defects"][0]["x_mm"], t0["defects"][0]["y_mm"], 3.0, "thin")
    lay, pose, img, truth = bellows(60, defects=[spec], colour="orange", light=GRADIENT, seed=41)
    assert _check(detect(img, lay.loops, lay.z, CAM, pose), truth).tp == 1


# ---- the bed seen through a layer (colour, not gray) ------------------------------------------
def _bed_layer(with_gap: bool, with_glint: bool = False):
    """A green layer on a light-blue bed (as the real first-layer photo has them): the bed is only
    ~20 % darker in gray, under the contrast floor; a 0.5 mm gap shows the bed itself."""
    from clp_klipper.vision.photo import photo_camera, region_loops

    ppm, w, h = 10.0, 400, 300
    rng = np.random.default_rng(3)
    img = np.empty((h, w, 3), np.float32)
    img[:] = (230, 150, 20)                                     # the bed (BGR)
    img[60:240, 80:320] = (100, 190, 100)                       # the layer
    if with_gap:
        img[140:145, 120:200] = (230, 150, 20)                  # 8 mm x 0.5 mm: the bed shows through
    if with_glint:
        cv2.circle(img, (260, 100), 3, (255, 255, 255), -1)     # a white glint: no bed colour
    img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
    img = cv2.GaussianBlur(img, (3, 3), 0)
    cam, pose, z = photo_camera(w, h, ppm)
    loops = region_loops([np.array([[80, 60], [320, 60], [320, 240], [80, 240]], float)], (w, h), ppm)
    return img, loops, z, cam, pose


def test_a_gap_that_shows_the_bed_is_found_by_its_colour():
    img, loops, z, cam, pose = _bed_layer(with_gap=True)
    det = detect(img, loops, z, cam, pose, register=False)
    assert det.judged and det.count >= 1, det.to_dict()
    spots = det.defects + det.gaps
    assert any(abs(d.centroid_px[0] - 160) < 25 and abs(d.centroid_px[1] - 142) < 6 for d in spots), det.to_dict()
    # gray alone does not see it (the bed is about as bright as the layer)
    off = detect(img, loops, z, cam, pose, DetectSettings(bed_chroma=0), register=False)
    assert off.judged and off.count == 0, off.to_dict()


def test_a_clean_layer_on_a_coloured_bed_and_a_white_glint_give_nothing():
    img, loops, z, cam, pose = _bed_layer(with_gap=False, with_glint=True)
    det = detect(img, loops, z, cam, pose, register=False)
    assert det.judged and det.count == 0, det.to_dict()


def test_bed_chroma_is_checked():
    with pytest.raises(ValueError):
        DetectSettings(bed_chroma=-1)


# Black filament under a glossy side light: frames of the held-out renderer's tuning seed (4242,
# `tools/vision_why.py --seeds 4242 --layers 216 --every black`: frames 11 and 184), with their light
# and pores. The speculars (glints, the sheen along the ridges) are as bright on black as on white;
# judged on the look with them, the ring around each pore read rough (1.41 mm pore: IQR/median 0.257)
# and the neighbourhood of a small one rough (0.50 mm pore: 1.64 /mm) and the pores were lost.
BLACK_GLOSSY = [
    (75, 4253, Light(gain=0.758, gradient=0.647, gradient_deg=257.8, vignetting=0.316, noise=1.70, blur_px=1.111,
                     glints=1.244, streaks=0.685),
     [(123.493, 107.114, 0.935), (127.571, 109.153, 1.179), (125.308, 102.98, 1.765), (121.509, 108.901, 1.412)]),
    (13, 4426, Light(gain=0.806, gradient=0.700, gradient_deg=161.9, vignetting=0.326, noise=3.96, blur_px=1.019,
                     glints=0.465, streaks=0.683),
     [(122.092, 107.309, 1.373), (131.198, 101.834, 0.496)]),
]


@pytest.mark.parametrize("layer,seed,light,pores", BLACK_GLOSSY)
def test_black_layer_under_glossy_light_keeps_its_pores(bellows, layer, seed, light, pores):
    specs = [DefectSpec(x, y, d, "pore") for x, y, d in pores]
    lay, pose, img, truth = bellows(layer, defects=specs, colour="black", light=light, seed=seed)
    det = detect(img, lay.loops, lay.z, CAM, pose)
    assert det.brightness["median"] < 64                # a dark layer: the speculars rule applies
    _check(det, truth, tol_mm=0.3)


def test_dark_layer_rule_needs_the_pore_to_stand_out(bellows):
    """On a dark layer a candidate's ring is judged against its own depth: a pore no deeper
    than 2.5 times its ring's low-side spread is texture (ring_cov_dark small enough rejects the
    pores of the frame above; with ring_cov_dark 0, the bright layers' std / median rule, a
    glint-ridden ring reads rough and pores are lost)."""
    layer, seed, light, pores = BLACK_GLOSSY[0]
    specs = [DefectSpec(x, y, d, "pore") for x, y, d in pores]
    lay, pose, img, truth = bellows(layer, defects=specs, colour="black", light=light, seed=seed)
    strict = detect(img, lay.loops, lay.z, CAM, pose, DetectSettings(ring_cov_dark=0.05))
    assert strict.judged and len(strict.defects) == 0
    plain = detect(img, lay.loops, lay.z, CAM, pose, DetectSettings(ring_cov_dark=0))
    assert plain.judged and len(plain.defects) < len(pores)
    with pytest.raises(ValueError):
        DetectSettings(ring_cov_dark=3)
