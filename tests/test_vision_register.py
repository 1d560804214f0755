"""Outline registration on rendered bellows layers: a pose error is taken back, a real hole at
a corner survives it, and an outline that fits nothing is refused, never counted."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from clp_klipper.bench.vision import bellows_file
from clp_klipper.bench.vision_real import transform_loops
from clp_klipper.gcode.moves import layer_moves
from clp_klipper.vision.camera import CameraModel
from clp_klipper.vision.detect import DetectSettings, detect
from clp_klipper.vision.pose import capture_pose
from clp_klipper.vision.register import RegisterSettings, register, registered_loops
from clp_klipper.vision.render import DefectSpec, Light, render_layer
from clp_klipper.vision.segment import xor_fill


@pytest.fixture(scope="module")
def bellows():
    return bellows_file(0.2)


def _frame(pf, idx, **kw):
    cam = CameraModel.example()
    lay = pf.layer(idx)
    pose = capture_pose(lay.bbox, lay.z, cam)
    img, truth = render_layer(cam, pose, lay.z, layer_moves(pf, lay), below=layer_moves(pf, pf.layer(idx - 1)),
                              height=lay.height, **kw)
    return cam, lay, pose, img, truth


def _residual(loops_back, loops_true) -> float:
    return float(np.concatenate([np.hypot(*(b.points - t.points).T) for b, t in zip(loops_back, loops_true)]).mean())


@pytest.mark.parametrize("dx,dy,deg", [(0.5, 0.0, 0.0), (0.0, -0.5, 1.0), (-0.35, 0.35, -1.0)])
def test_pose_error_is_taken_back(bellows, dx, dy, deg):
    cam, lay, pose, img, _ = _frame(bellows, 60, colour="grey", light=Light(gradient=0.3, vignetting=0.3), seed=3)
    off = transform_loops(lay.loops, dx, dy, deg)
    before = _residual(off, lay.loops)
    reg = register(img, off, lay.z, cam, pose)
    assert reg.ok, reg.note
    after = _residual(registered_loops(off, lay.z, cam, pose, reg), lay.loops)
    assert before > 0.45
    assert after < 0.12, (reg.to_dict(), after)
    # the correction is reported in the bed frame, undoing the error
    assert abs(reg.dx_mm + dx) < 0.16 and abs(reg.dy_mm + dy) < 0.16 and abs(reg.bed_deg + deg) < 0.5


def test_misregistration_is_counted_as_defects_without_registration(bellows):
    cam, lay, pose, img, truth = _frame(bellows, 60, colour="white", seed=5)
    off = transform_loops(lay.loops, 0.5, 0.3, 1.0)
    plain = detect(img, off, lay.z, cam, pose, register=False)
    fixed = detect(img, off, lay.z, cam, pose)
    assert plain.judged and plain.count > 0           # the offset band along the walls reads as defects
    assert fixed.judged and fixed.count == 0, fixed.to_dict()["defects"]
    assert fixed.registration["ok"] and fixed.registration["shift_mm"] > 0.3


def test_a_real_hole_at_a_corner_is_not_explained_away(bellows):
    pf = bellows
    lay = pf.layer(20)                                     # chambers and the solid base's corners
    x0, y0, x1, y1 = lay.bbox
    # a 1 mm hole 1.15 mm inside the outline, as near the part's lower-left corner as that allows
    k = 20.0
    m = xor_fill([(lp.points - (x0 - 1, y0 - 1)) * k for lp in lay.loops], (0, 0, int((x1 - x0 + 2) * k), int((y1 - y0 + 2) * k)))
    dist = cv2.distanceTransform(m, cv2.DIST_L2, 5) / k
    ys, xs = np.nonzero((dist >= 1.1) & (dist <= 1.2))
    i = int(np.argmin(np.hypot(xs / k - 1, ys / k - 1)))
    hx, hy = x0 - 1 + xs[i] / k, y0 - 1 + ys[i] / k
    cam, lay, pose, img, truth = _frame(pf, 20, colour="red", seed=9, defects=[DefectSpec(hx, hy, 1.0, "hole")])
    off = transform_loops(lay.loops, -0.4, 0.4, 0.0)
    det = detect(img, off, lay.z, cam, pose)
    assert det.judged
    t = truth["defects"][0]
    hits = [d for d in det.defects if math.hypot(d.x_mm - t["x_mm"], d.y_mm - t["y_mm"]) < 0.6]
    assert hits, (t, det.to_dict()["defects"])
    # positions come back in the frame of the outline given (the G-code's, which the camera
    # model mis-placed by the pose error), not where the uncorrected model put them
    assert math.hypot(hits[0].x_mm - (t["x_mm"] - 0.4), hits[0].y_mm - (t["y_mm"] + 0.4)) < 0.2


def test_an_outline_that_fits_nothing_is_not_judged(bellows):
    cam, lay, pose, img, _ = _frame(bellows, 60, colour="white", defects=2, seed=2)
    far = transform_loops(lay.loops, 4.0, -3.0, 0.0)      # beyond the +-1.5 mm search: a wrong pose
    det = detect(img, far, lay.z, cam, pose)
    assert not det.judged and det.count is None
    assert "not registered" in det.quality and det.registration["ok"] is False
    # and an empty bed (nothing printed in view) is refused too
    other = lay.loops
    blank = np.full_like(img, 20)
    blank += np.random.default_rng(0).integers(0, 6, blank.shape, dtype=np.uint8)
    det2 = detect(blank, other, lay.z, cam, pose)
    assert not det2.judged and det2.count is None


@pytest.mark.parametrize("idx,dx,dy", [(96, 0.0, 2.5), (60, 2.5, 0.0), (96, 3.0, 0.0)])
def test_an_outline_locked_onto_a_neighbouring_wall_is_not_judged(bellows, idx, dx, dy):
    """The bellows' chambers repeat ~2.5 mm apart: an outline moved that far (beyond the 1.5 mm
    search, a slipped mount) sits on the neighbouring walls with a peak as sharp as the right
    pose's (fit 2.6-3.5 here), and was judged with 3-14 "defects". Its outer wall then lies on
    nothing for 5 mm or more: refused, with the reason. The right pose has no such stretch."""
    cam, lay, pose, img, _ = _frame(bellows, idx, colour="grey", light=Light(), seed=1)
    det = detect(img, transform_loops(lay.loops, dx, dy, 0.0), lay.z, cam, pose)
    assert not det.judged and det.count is None, det.registration
    assert det.registration["fit"] > 2.0                      # the fit alone would have passed it
    assert det.registration["blind_mm"] > 5.0 and "lie on no edge" in det.quality, det.registration
    right = detect(img, lay.loops, lay.z, cam, pose)
    assert right.judged and right.registration["blind_mm"] <= 1.0, right.registration
    # the rule is what refuses it: off, the same frame is counted again
    off = detect(img, transform_loops(lay.loops, dx, dy, 0.0), lay.z, cam, pose, register=RegisterSettings(max_blind_mm=0))
    assert off.judged and off.count, off.registration


def test_an_outline_hidden_by_something_known_is_unseen_not_blind(bellows):
    """A clip across the part hides 6 mm of its outline: refused as a blind stretch, unless the
    caller says where the clip is (`ignore`): there the outline is unseen, and the rest is judged."""
    cam, lay, pose, img, _ = _frame(bellows, 96, colour="grey", light=Light(), seed=1)
    x0 = detect(img, lay.loops, lay.z, cam, pose).roi[0]          # the part's left end in the frame
    ppm = cam.px_per_mm(pose, lay.z)
    a, b = x0 + int(2 * ppm), x0 + int(8 * ppm)
    clip, ignore = img.copy(), np.zeros(img.shape[:2], np.uint8)
    clip[:, a:b] = 40
    ignore[:, a:b] = 255
    det = detect(clip, lay.loops, lay.z, cam, pose)
    assert not det.judged and det.registration["blind_mm"] > 3.0, det.registration
    det = detect(clip, lay.loops, lay.z, cam, pose, ignore=ignore)
    assert det.judged and det.count == 0 and det.registration["blind_mm"] <= 1.0, det.registration


def test_registration_settings_are_checked():
    with pytest.raises(ValueError):
        RegisterSettings(search_mm=0)
    with pytest.raises(ValueError):
        RegisterSettings(min_fit=0.5)
    with pytest.raises(ValueError):
        RegisterSettings(max_blind_mm=-1)
    with pytest.raises(ValueError):
        DetectSettings(ring_mm=(0.5, 0.2))


@pytest.mark.parametrize("ppm", [35.8, 25.0, 14.3])
def test_a_sharp_outline_is_found_where_it_is(ppm):
    """A bright square on a dark bed drawn exactly where the outline is: registration leaves it
    there (no half-pixel bias from the reduced-resolution levels)."""
    from clp_klipper.vision.register import register_contours

    h, w = 600, 800
    sq = np.array([[250.0, 150.0], [560.0, 150.0], [560.0, 430.0], [250.0, 430.0]])
    img = np.full((h, w), 30, np.uint8)
    cv2.fillPoly(img, [np.round(sq * 16).astype(np.int32)], 200, cv2.LINE_AA, shift=4)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    # fillPoly's edge lies between pixels 249 and 250 (gray 95 -> 158): ~0.45 px inside the polygon
    for d in (0.0, 0.5, -0.5):
        reg = register_contours(img, [sq + (d, d)], ppm, RegisterSettings(search_scale=0.0, search_deg=0.0))
        assert reg.ok, reg.note
        assert abs(reg.dx_px + d + 0.45) < 0.8 and abs(reg.dy_px + d + 0.45) < 0.8, (d, reg.to_dict())


# Two of the vision-real bench's pose-error layers (seed 7) where the search used to stop a
# step off: half a degree (layer 120, blue) and 1 % small in scale (layer 85, yellow).
@pytest.mark.parametrize("idx,colour,defects,light,dxy,deg,seed", [
    (120, "blue", 0, dict(gain=0.615, gradient=0.415, gradient_deg=72.2, vignetting=0.166, noise=0.81, blur_px=1.76),
     (0.2824, 0.4126), -1.0, 11),
    (85, "yellow", 3, dict(gain=1.023, gradient=0.217, gradient_deg=215.3, vignetting=0.027, noise=2.04, blur_px=1.05),
     (0.2934, 0.4049), -1.0, 13),
])
def test_the_search_does_not_stop_a_step_off(bellows, idx, colour, defects, light, dxy, deg, seed):
    cam, lay, pose, img, _ = _frame(bellows, idx, colour=colour, light=Light(**light, glints=0.0, streaks=0.0),
                                    defects=defects, seed=seed)
    off = transform_loops(lay.loops, dxy[0], dxy[1], deg)
    reg = register(img, off, lay.z, cam, pose)
    assert reg.ok, reg.note
    after = _residual(registered_loops(off, lay.z, cam, pose, reg), lay.loops)
    assert after <= 0.06, (reg.to_dict(), after)
    assert abs(reg.bed_deg + deg) < 0.2 and abs(reg.scale - 1.0) < 0.006, reg.to_dict()


def test_the_longest_blind_stretch_runs_round_each_loop():
    from clp_klipper.vision.register import _longest_blind

    w = np.array([1, 1, 0, 0, 1, 0, 1, 1, 1], bool)            # one loop of 9: the run 6,7,8,0,1 wraps round
    assert _longest_blind(w, [(9, 0.5)]) == 2.5
    # two loops: runs do not join across them; a loop all weak is all of it
    w2 = np.array([0, 1, 1, 1, 0, 1, 1, 0], bool)
    assert _longest_blind(w2, [(4, 1.0), (4, 1.0)]) == 3.0
    assert _longest_blind(np.ones(4, bool), [(4, 2.0)]) == 8.0
    assert _longest_blind(np.zeros(6, bool), [(6, 1.0)]) == 0.0
