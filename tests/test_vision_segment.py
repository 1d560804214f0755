"""Segmentation: XOR of the filled, projected loops, cropped to their ROI, eroded by a margin."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from clp_klipper.gcode.index import index_file
from clp_klipper.vision.camera import CameraModel
from clp_klipper.vision.pose import capture_pose
from clp_klipper.vision.render import rect_loop
from clp_klipper.vision.segment import erode_px, segment

CAM = CameraModel.example()
Z = 4.0


def _mask_at(seg, cam, pose, xy):
    """Is bed point xy inside the (eroded) mask?"""
    px = cam.project_xy(np.array([xy]), Z, pose)[0] - seg.offset
    c, r = int(round(px[0])), int(round(px[1]))
    if not (0 <= r < seg.mask.shape[0] and 0 <= c < seg.mask.shape[1]):
        return False
    return bool(seg.mask[r, c])


def test_part_with_inner_hole():
    loops = [rect_loop(100, 90, 124, 110, "a"), rect_loop(108, 96, 116, 104, "a")]
    pose = capture_pose((100, 90, 124, 110), Z, CAM)
    seg = segment(loops, Z, CAM, pose, margin_mm=0.25)
    assert _mask_at(seg, CAM, pose, (103, 100))            # wall material
    assert not _mask_at(seg, CAM, pose, (112, 100))        # the hole
    assert not _mask_at(seg, CAM, pose, (98, 100))         # outside
    # area: (24*20 - 8*8) mm2, less the 0.25 mm margin along both walls
    ppm = seg.px_per_mm
    raw_mm2 = np.count_nonzero(seg.layer_mask) / ppm ** 2
    assert raw_mm2 == pytest.approx(24 * 20 - 8 * 8, rel=0.01)
    eroded_mm2 = np.count_nonzero(seg.mask) / ppm ** 2
    expect = (24 - 0.5) * (20 - 0.5) - (8 + 0.5) * (8 + 0.5)
    assert eroded_mm2 == pytest.approx(expect, rel=0.015)
    # cropped to the contours: a small part of the 4K frame
    x0, y0, x1, y1 = seg.roi
    assert (x1 - x0) * (y1 - y0) < 0.1 * CAM.width * CAM.height
    assert seg.mask.shape == (y1 - y0, x1 - x0)


def test_two_objects_and_nested_walls():
    # Object a: a ring with an island inside its hole (nested walls); object b beside it.
    loops = [rect_loop(95, 95, 110, 112, "a"), rect_loop(98, 98, 107, 109, "a"), rect_loop(101, 101, 104, 106, "a"),
             rect_loop(114, 95, 130, 112, "b")]
    pose = capture_pose((95, 95, 130, 112), Z, CAM)
    seg = segment(loops, Z, CAM, pose)
    assert _mask_at(seg, CAM, pose, (96.5, 100))          # a's ring
    assert not _mask_at(seg, CAM, pose, (99.5, 100))       # a's hole
    assert _mask_at(seg, CAM, pose, (102.5, 103))          # the island inside the hole
    assert _mask_at(seg, CAM, pose, (122, 103))            # object b
    assert not _mask_at(seg, CAM, pose, (112, 103))        # between the objects
    # Object b excluded during the print: left out entirely.
    seg_ex = segment(loops, Z, CAM, pose, excluded={"b"})
    assert not _mask_at(seg_ex, CAM, pose, (122, 103))
    assert _mask_at(seg_ex, CAM, pose, (96.5, 100))
    assert seg_ex.roi[2] < seg.roi[2]                      # ROI shrinks to what is left


def test_layer_out_of_view_is_empty():
    loops = [rect_loop(100, 90, 124, 110)]
    seg = segment(loops, Z, CAM, (10.0, 10.0, Z + 1))      # nozzle far away: the part is not in the frame
    assert seg.empty


def test_octagon_erosion_close_to_a_disc():
    m = np.zeros((400, 400), np.uint8)
    m[50:350, 50:350] = 255
    for r in (3, 9, 14):
        out = erode_px(m, r)
        ys, xs = np.nonzero(out)
        assert xs.min() == 50 + r and xs.max() == 349 - r
    ring = np.zeros((400, 400), np.uint8)
    cv2.circle(ring, (200, 200), 150, 255, -1)
    out = erode_px(ring, 20)
    area = np.count_nonzero(out)
    assert area == pytest.approx(np.pi * 130 ** 2, rel=0.03)


def test_bellows_layers_segment(bundled_bellow):
    pf = index_file(bundled_bellow(0.2))
    for i in (10, 60, 100):
        lay = pf.layer(i)
        pose = capture_pose(lay.bbox, lay.z, CAM)
        seg = segment(lay.loops, lay.z, CAM, pose)
        assert seg.in_frame and not seg.empty
        # XOR of the loops = even-odd area: a loop nested in an odd number of others is a hole
        expect = 0.0
        for lp in lay.loops:
            p0 = tuple(float(v) for v in lp.points[0])
            depth = sum(cv2.pointPolygonTest(o.points.astype(np.float32).reshape(-1, 1, 2), p0, False) > 0
                        for o in lay.loops if o is not lp)
            expect += (-1) ** depth * abs(lp.area)
        got = np.count_nonzero(seg.layer_mask) / seg.px_per_mm ** 2
        assert got == pytest.approx(expect, rel=0.02)


def test_the_frames_edge_is_no_wall():
    """A layer that runs on past the frame: the margin comes off its walls, not off the frame's
    edge (a hole cut by the frame is still judged on the part in view)."""
    from clp_klipper.vision.photo import frame_region, photo_camera, region_loops

    w, h, ppm = 200, 160, 25.0
    cam, pose, z = photo_camera(w, h, ppm)
    seg = segment(region_loops(frame_region((w, h)), (w, h), ppm), z, cam, pose, margin_mm=0.25)
    assert seg.mask.shape == (h, w) and seg.mask.all()           # the whole frame, no margin at its edge
    inset = segment(region_loops(frame_region((w, h), 20), (w, h), ppm), z, cam, pose, margin_mm=0.25)
    ys, xs = np.nonzero(inset.mask)
    assert xs.min() + inset.roi[0] == 20 + 6 and ys.min() + inset.roi[1] == 20 + 6   # a wall inside the frame: 0.25 mm off
    # a layer cut by the frame's left edge only: eroded from its other walls, not from x = 0
    half = [np.array([[-30, 40], [120, 40], [120, 120], [-30, 120]], float)]
    seg = segment(region_loops(half, (w, h), ppm), z, cam, pose, margin_mm=0.25)
    ys, xs = np.nonzero(seg.mask)
    assert xs.min() + seg.roi[0] == 0
    assert 120 - 7 <= xs.max() + seg.roi[0] <= 120 - 5 and 40 + 5 <= ys.min() + seg.roi[1] <= 40 + 7
    out = erode_px(np.full((30, 30), 255, np.uint8), 5, (True, False, False, False))
    assert out[5:-5, 0].all() and not out[:, -5:].any() and not out[:5].any()
