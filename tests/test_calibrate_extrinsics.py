"""The printed target, its capture poses, the finder and T_camera_nozzle from rendered views of it."""
from __future__ import annotations

import math
import re

import calibrate_synth as S
import cv2
import numpy as np
import pytest

from clp_klipper.errors import CalibrationError
from clp_klipper.gcode.target import PrintSettings, target_gcode
from clp_klipper.vision import calibrate as cal
from clp_klipper.vision.camera import CameraModel

BED = (0.0, 0.0, 250.0, 210.0)


@pytest.fixture(scope="module")
def spec():
    return cal.TargetSpec.for_nozzle(0.4, center=(120.0, 100.0))


@pytest.fixture(scope="module")
def poses(spec):
    return cal.capture_poses(spec, S.rough_guess(S.true_camera()), BED)


@pytest.fixture(scope="module")
def views(spec, poses):
    return S.target_views(spec, poses)


# ---- the target and its G-code --------------------------------------

def test_target_is_sized_for_the_nozzle():
    t4 = cal.TargetSpec.for_nozzle(0.4, center=(100, 100))
    t8 = cal.TargetSpec.for_nozzle(0.8, center=(100, 100))
    assert t4.square_mm == 3.0 and t4.pitch_mm == 6.0 and t4.z_top == pytest.approx(0.4)
    assert t8.square_mm == 6.0 and t8.pitch_mm == 12.0
    f = t4.features()
    assert f.shape == (20, 3) and np.allclose(f[:, :2].mean(0), (100, 100))
    with pytest.raises(CalibrationError, match="too small"):
        cal.TargetSpec(square_mm=1.0)
    with pytest.raises(CalibrationError, match="marker"):
        cal.TargetSpec(marker=(0, 0))


def _run_gcode(text: str):
    """A small interpreter of what target_gcode writes (G90 XYZ, M83 E): moves and the retraction state."""
    pos = {"X": None, "Y": None, "Z": None}
    retracted, moves, modes = 0.0, [], set()
    for raw in text.splitlines():
        line = raw.split(";")[0].strip()
        if not line:
            continue
        word = line.split()[0]
        if word in ("G90", "M83", "G91", "M82"):
            modes.add(word)
        if word not in ("G0", "G1"):
            continue
        vals = dict((m[0], float(m[1:])) for m in re.findall(r"[XYZEF]-?\d+\.?\d*", line))
        xy_move = "X" in vals or "Y" in vals
        for k in "XYZ":
            if k in vals:
                pos[k] = vals[k]
        e = vals.get("E", 0.0)
        if e < 0:
            assert not xy_move, f"retraction with a move: {raw}"
            retracted += -e
        elif e > 0 and not xy_move:
            assert retracted > 0, f"unretract without a retraction: {raw}"
            retracted -= e
        elif e > 0:
            assert abs(retracted) < 1e-9, f"extruding while retracted: {raw}"
        moves.append((dict(pos), e, xy_move))
    return moves, retracted, modes


def test_target_gcode_is_safe(spec, poses):
    text = target_gcode(spec, BED, PrintSettings(), poses, visit="dwell")
    moves, retracted, modes = _run_gcode(text)
    assert abs(retracted) < 1e-9, "every retraction is balanced"
    assert modes == {"G90", "M83"}
    for p, e, xy in moves:
        if p["X"] is not None:
            assert BED[0] <= p["X"] <= BED[2] and BED[1] <= p["Y"] <= BED[3]
        if e > 0 and xy:
            assert p["Z"] in (pytest.approx(0.2), pytest.approx(0.4)), "prints only on the two layers"
    # travels over the printed part are lifted; the capture moves never go below the poses' Z
    for (a, _, _), (b, e, xy) in zip(moves, moves[1:]):
        if xy and e == 0 and a["Z"] is not None and a["Z"] <= 0.4 + 1e-9:
            pytest.fail(f"travel at layer height from {a} to {b}")
    zs = [p["Z"] for p, e, xy in moves if xy and e == 0]
    assert min(zs) > 0.4
    # the layer markers other tools read
    assert text.count(";LAYER_CHANGE") == 2 and ";Z:0.4" in text
    assert text.count("M117 clp pose") == len(poses) and text.count("G4 P3000") == len(poses)
    # heaters off before the head tours the poses
    assert text.index("M104 S0") < text.index("; pose 1")


def test_target_squares_put_their_outer_edge_at_the_designed_size(spec):
    text = target_gcode(spec, BED)
    block = text.split("; square 0\n")[1].split("; square 1\n")[0]
    xs = [float(v) for v in re.findall(r"G1 X(-?[\d.]+) Y[-\d.]+ E", block)]
    ys = [float(v) for v in re.findall(r"G1 X[-\d.]+ Y(-?[\d.]+) E", block)]
    c, w = spec.features()[0], 1.125 * spec.nozzle
    assert max(xs) + w / 2 == pytest.approx(c[0] + spec.square_mm / 2, abs=1e-3)
    assert min(ys) - w / 2 == pytest.approx(c[1] - spec.square_mm / 2, abs=1e-3)


def test_target_gcode_refuses_a_target_off_the_bed():
    off = cal.TargetSpec.for_nozzle(0.4, center=(10.0, 100.0))
    with pytest.raises(CalibrationError, match="does not fit on the bed"):
        target_gcode(off, BED)


def test_pause_visits_use_the_firmwares_pause(spec, poses):
    k = target_gcode(spec, BED, PrintSettings(flavor="klipper"), poses, visit="pause")
    m = target_gcode(spec, BED, PrintSettings(flavor="marlin"), poses, visit="pause")
    assert k.count("\nPAUSE\n") == len(poses) and m.count("\nM0 ") == len(poses)
    # the motors' idle timeout is pushed out (30 min) before the tour, never a plain M84 that drops the homing
    assert k.index("SET_IDLE_TIMEOUT TIMEOUT=1800") < k.index("; pose 1")
    assert m.index("M84 S1800") < m.index("; pose 1") and "\nM84\n" not in m


def test_poses_see_the_target_with_the_real_camera_too(spec, poses):
    """Poses are planned with a rough guess; the real camera (2 mm and 4 deg away from it) still sees it all."""
    true = S.true_camera()
    assert len(poses) == 15 and len({p[2] for p in poses}) == 3
    for p in poses:
        assert p[2] >= spec.z_top + 3 - 1e-9
        assert true.sees(np.vstack(spec.outlines()), p, margin_px=10)
    # the poses differ in position: the views are not all alike
    xy = np.array([p[:2] for p in poses])
    assert np.ptp(xy[:, 0]) > 10 and np.ptp(xy[:, 1]) > 10


def test_poses_document_round_trip(spec, poses):
    import json
    doc = cal.poses_document(spec, poses)
    spec2, poses2 = cal.load_poses_document(json.dumps(doc))
    assert spec2 == spec and np.allclose(poses2, poses, atol=1e-3)
    with pytest.raises(CalibrationError, match="not a poses file"):
        cal.load_poses_document('{"a": 1}')
    with pytest.raises(CalibrationError, match="not valid JSON"):
        cal.load_poses_document("{")


# ---- finding the squares ---------------------------------------------

def test_finder_returns_the_squares_in_order(spec, poses, views):
    true = S.true_camera()
    for p, (_, img) in list(zip(poses, views))[:5]:
        det = cal.find_target(img, spec)
        assert det.pixels is not None, det.reason
        err = det.pixels - cal.centroid_bias(true, spec, p) - true.project(spec.features(), p)
        assert np.sqrt(np.mean(np.sum(err ** 2, axis=1))) < 0.1


@pytest.mark.parametrize("roll", [90.0, 180.0, -135.0])
def test_finder_is_not_fooled_by_a_rolled_camera(spec, roll):
    """A camera mounted rotated about its axis: the marker still names every square."""
    true = S.true_camera()
    Rz = cv2.Rodrigues(np.array([0, 0, math.radians(roll)]))[0]
    T = true.T_camera_nozzle.copy()
    T[:3, :3], T[:3, 3] = Rz @ T[:3, :3], Rz @ T[:3, 3]
    cam = CameraModel(true.image_size, true.camera_matrix, true.dist_coeffs, T)
    p = cal.capture_poses(spec, cam, BED, lifts=(5.0,))[2]
    img = cal.render_target_view(cam, spec, p, seed=4)
    det = cal.find_target(img, spec)
    assert det.pixels is not None, det.reason
    assert np.abs(det.pixels - cam.project(spec.features(), p)).max() < 0.6


def test_finder_reports_mirrored_blank_and_dark_on_light(spec, poses, views):
    img = views[0][1]
    assert "mirrored" in cal.find_target(cv2.flip(img, 1), spec).reason
    assert cal.find_target(np.full_like(img, 90), spec).reason == "blank image"
    # dark filament on a light bed
    true = S.true_camera()
    tex = cal.target_texture(spec, bed_level=200.0, print_level=60.0)
    dark = cal.render_target_view(true, spec, poses[0], texture=tex, background=200.0, seed=9)
    det = cal.find_target(dark, spec)
    assert det.pixels is not None and det.polarity == "dark"
    # half the target out of view
    crop = img.copy()
    crop[:, : int(true.project(spec.features(), poses[0])[:, 0].mean())] = 70
    assert cal.find_target(crop, spec).pixels is None


# ---- solving T_CN ----------------------------------------------------

def test_T_CN_recovered_within_0p2_mm_and_0p2_deg(spec, poses, views):
    guess = S.rough_guess(S.true_camera())
    res = cal.solve_extrinsics(guess, spec, poses, views)
    dmm, ddeg = S.pose_error(res.T_camera_nozzle, S.true_T_CN())
    assert dmm < 0.2 and ddeg < 0.2, (dmm, ddeg)
    assert len(res.inliers) == len(poses)
    assert res.residual_mm_rms < 0.05 and res.residual_mm_max < 0.15
    # the rough guess itself was millimetres and degrees off
    g_mm, g_deg = S.pose_error(guess.T_camera_nozzle, S.true_T_CN())
    assert g_mm > 2 and g_deg > 3


def test_T_CN_with_intrinsics_recovered_from_board_views(spec, poses, views):
    """The whole chain: intrinsics from rendered board views, then T_CN from the target."""
    intr = cal.calibrate_intrinsics(S.board_views(12, seed=3), S.BOARD)
    model = CameraModel(intr.image_size, intr.camera_matrix, intr.dist_coeffs, S.rough_guess(S.true_camera()).T_camera_nozzle)
    res = cal.solve_extrinsics(model, spec, poses, views)
    dmm, ddeg = S.pose_error(res.T_camera_nozzle, S.true_T_CN())
    assert dmm < 0.2 and ddeg < 0.2, (dmm, ddeg)


def test_views_out_of_pose_order_are_dropped(spec, poses, views):
    swapped = list(views)
    swapped[3], swapped[9] = swapped[9], swapped[3]
    res = cal.solve_extrinsics(S.rough_guess(S.true_camera()), spec, poses, swapped)
    dropped = [v.name for v in res.views if not v.inlier]
    assert sorted(dropped) == sorted([views[3][0], views[9][0]])
    assert all("disagrees" in v.reason for v in res.views if not v.inlier)
    dmm, ddeg = S.pose_error(res.T_camera_nozzle, S.true_T_CN())
    assert dmm < 0.2 and ddeg < 0.2


def test_bad_image_sets_are_refused_with_a_reason(spec, poses, views):
    guess = S.rough_guess(S.true_camera())
    with pytest.raises(CalibrationError, match="14 images for 15 poses"):
        cal.solve_extrinsics(guess, spec, poses, views[:14])
    blank = [(n, np.full_like(img, 80)) for n, img in views]
    blank[0] = views[0]
    with pytest.raises(CalibrationError, match=r"found in 1 of 15 images, 3 needed \(pose02.png: blank image"):
        cal.solve_extrinsics(guess, spec, poses, blank)
    shuffled = views[1:] + views[:1]
    with pytest.raises(CalibrationError, match="agree on T_camera_nozzle: check the images are in pose order"):
        cal.solve_extrinsics(guess, spec, poses, shuffled)
    with pytest.raises(CalibrationError, match=r"residual 0.0\d\d mm RMS at the bed is above the bound 0.001 mm"):
        cal.solve_extrinsics(guess, spec, poses, views, max_residual_mm=0.001)


def test_check_measures_how_far_the_overlay_is_off(spec, poses, views):
    true = S.true_camera()
    ok = cal.check_target(views[0][1], true, spec, poses[0])
    assert ok["found"] and ok["error_mm_rms"] < 0.05
    shifted = CameraModel(true.image_size, true.camera_matrix, true.dist_coeffs, true.T_camera_nozzle.copy())
    shifted.T_camera_nozzle[:3, 3] += shifted.T_camera_nozzle[:3, :3] @ np.array([-1.0, 0.0, 0.0])  # camera 1 mm further +X
    off = cal.check_target(views[0][1], shifted, spec, poses[0])
    assert off["found"] and off["error_mm_rms"] == pytest.approx(1.0, abs=0.1)
    ann = cal.overlay(views[0][1], true, poses[0], spec.outlines(), ok["detected_px"], ["x"])
    assert ann.shape == (720, 1280, 3) and (ann[..., 1] > ann[..., 0] + 100).sum() > 500  # green outlines drawn


def test_finder_ignores_clutter_on_the_bed(spec, poses):
    """The prime line, a blob the size of a square and a bigger one (a clip) near the target."""
    true = S.true_camera()
    tex, origin, mm = cal.target_texture(spec)
    x0, y0, x1, y1 = spec.bbox()
    to_px = lambda x, y: (int(round((x - origin[0]) / mm)), int(round((y - origin[1]) / mm)))
    cv2.line(tex, to_px(x0 - 20, y0 - 8), to_px(x1 + 20, y0 - 8), 190.0, int(0.45 / mm))    # a prime line
    cv2.circle(tex, to_px(x1 + 6, (y0 + y1) / 2), int(1.7 / mm), 190.0, -1)                  # a square-sized blob
    cv2.rectangle(tex, to_px(x0 - 12, y1 + 3), to_px(x0 - 4, y1 + 9), 190.0, -1)              # a clip
    for k, p in enumerate(poses[:5]):
        img = cal.render_target_view(true, spec, p, texture=(tex, origin, mm), seed=20 + k)
        det = cal.find_target(img, spec)
        assert det.pixels is not None, det.reason
        err = det.pixels - cal.centroid_bias(true, spec, p) - true.project(spec.features(), p)
        assert np.abs(err).max() < 0.3
