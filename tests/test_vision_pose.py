"""Camera model use: projection round-trips, the capture pose, tiling and the merge (real OpenCV)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from clp_klipper.control.ports import BedLimits
from clp_klipper.vision.camera import CameraModel, look_down_T_CN
from clp_klipper.vision.detect import DetectSettings, detect
from clp_klipper.vision.pose import capture_pose, merge_tiles, plan_capture, usable_rect
from clp_klipper.vision.render import DefectSpec, Light, render_layer, synthetic_layer


def _lens(cam: CameraModel, dist) -> CameraModel:
    return CameraModel(cam.image_size, cam.camera_matrix, np.asarray(dist, float), cam.T_camera_nozzle)


CAMERAS = {
    "straight": CameraModel.example(),
    "tilted": CameraModel.example(tilt_deg=12.0),
    "distorted": _lens(CameraModel.example(), [-0.12, 0.05, 0.001, -0.0008, -0.01]),
    "tilted+distorted": _lens(CameraModel.example(tilt_deg=-8.0), [0.09, -0.03, 0.0, 0.0, 0.0]),
}


@pytest.mark.parametrize("name", list(CAMERAS))
def test_projection_round_trip_bed_pixel_bed(name):
    cam = CAMERAS[name]
    z = 6.2
    bbox = (100.0, 90.0, 130.0, 112.0)
    pose = capture_pose(bbox, z, cam)
    rng = np.random.default_rng(5)
    fp = cam.footprint(pose, z, margin_px=40)
    lo, hi = fp.min(axis=0), fp.max(axis=0)
    pts = rng.uniform(lo, hi, size=(4000, 2))
    px = cam.project_xy(pts, z, pose)
    inside = (px[:, 0] > 40) & (px[:, 0] < cam.width - 40) & (px[:, 1] > 40) & (px[:, 1] < cam.height - 40)
    assert inside.sum() > 1000
    back = cam.pixel_to_bed(px[inside], pose, z)
    err = np.hypot(*(back - pts[inside]).T)
    assert err.max() < 0.05, f"{name}: worst round trip {err.max():.4f} mm"


def test_capture_pose_centres_the_layer_and_lifts():
    cam = CameraModel.example()
    bbox = (111.2, 98.6, 138.8, 111.4)
    z = 8.0
    pose = capture_pose(bbox, z, cam, lift=1.0)
    assert pose[2] == pytest.approx(z + 1.0)
    centre = cam.project_xy(np.array([[(bbox[0] + bbox[2]) / 2, (bbox[1] + bbox[3]) / 2]]), z, pose)[0]
    assert np.allclose(centre, cam.camera_matrix[:2, 2], atol=0.5)
    assert cam.px_per_mm(pose, z) == pytest.approx(35.8, rel=1e-3)   # the paper's resolution
    corners = np.array([[bbox[0], bbox[1], z], [bbox[2], bbox[1], z], [bbox[2], bbox[3], z], [bbox[0], bbox[3], z]])
    assert cam.sees(corners, pose, margin_px=100)
    with pytest.raises(ValueError):
        capture_pose(bbox, z, cam, lift=0.0)


def test_capture_pose_stays_inside_the_bed():
    cam = CameraModel.example()          # camera 40 mm in -Y of the nozzle: a part near y=0 needs the nozzle at y~40
    bed = BedLimits(0, 0, 250, 210, 210)
    pose = capture_pose((10, 190, 30, 205), 2.0, cam, bed)
    assert bed.contains(pose[0], pose[1]) and pose[1] == 210.0
    plan = plan_capture((10, 190, 30, 205), 2.0, cam, bed)
    assert not plan.complete            # the camera cannot reach that far back: said, not hidden


def test_tilted_camera_pose_centres_too():
    cam = CameraModel.example(tilt_deg=15.0)
    bbox = (100.0, 100.0, 120.0, 110.0)
    pose = capture_pose(bbox, 3.0, cam)
    c = cam.project_xy(np.array([[110.0, 105.0]]), 3.0, pose)[0]
    assert np.allclose(c, cam.camera_matrix[:2, 2], atol=0.5)


def test_usable_rect_inside_frame():
    cam = CameraModel.example(tilt_deg=10.0)
    x0, y0, x1, y1 = usable_rect(cam, 1.0, 48)
    pts = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float)
    assert cam.sees(pts, (0.0, 0.0, 1.0), margin_px=47)
    assert x1 - x0 > 90 and y1 - y0 > 45


# A small, low-resolution camera (8.9 px/mm, 107 x 60 mm view) so a part two frames wide
# renders quickly; the geometry is the paper-like camera's, scaled.
def _small_camera() -> CameraModel:
    f = 8.95 * 56.0
    K = np.array([[f, 0, 480.0], [0, f, 270.0], [0, 0, 1]])
    return CameraModel((960, 540), K, np.zeros(5), look_down_T_CN((0.0, -40.0, 55.0)))


def test_tiles_cover_a_large_layer_and_merge_counts_each_defect_once():
    cam = _small_camera()
    part = (20.0, 60.0, 200.0, 100.0)                       # 180 mm long: does not fit one 107 mm frame
    loops, strokes = synthetic_layer([(part, [], "long")], line_width=0.45)
    z = 3.0
    plan = plan_capture(part, z, cam, BedLimits(0, 0, 250, 210, 210), overlap_mm=10.0)
    assert len(plan.views) >= 2 and plan.complete
    # Defects chosen on cell boundaries (seen by two frames) and inside cells.
    edge_x = plan.views[0].cell[2]
    defects = [DefectSpec(edge_x + 0.4, 80.0, 4.0), DefectSpec(edge_x - 2.0, 70.0, 3.0),
               DefectSpec(40.0, 90.0, 5.0), DefectSpec(185.0, 75.0, 3.5)]
    settings = DetectSettings(min_defect_mm=1.5, margin_mm=0.5)
    dets = []
    for k, view in enumerate(plan.views):
        img, truth = render_layer(cam, view.nozzle, z, strokes, defects=defects, seed=k, light=Light(gradient=0.1, noise=1.0))
        dets.append(detect(img, loops, z, cam, view.nozzle, settings))
    seen_twice = sum(1 for d in defects if sum(any(math.hypot(x.x_mm - d.x_mm, x.y_mm - d.y_mm) < 1.0 for x in det.defects) for det in dets) > 1)
    assert seen_twice >= 1                                  # the overlap really double-sees
    merged = merge_tiles(plan, dets)
    assert merged.judged and merged.count == len(defects)
    for d in defects:
        assert any(math.hypot(x.x_mm - d.x_mm, x.y_mm - d.y_mm) < 0.5 for x in merged.defects)
    assert merged.views == len(plan.views)
