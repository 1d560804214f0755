"""The speed paths of detection give the numbers of the plain ones (tools/vision_same.py compares
whole checkouts; these pin the pieces): the histogram medians, the batched registration probes,
register() given the projection, and frames judged in turn."""
from __future__ import annotations

import numpy as np
import pytest

from clp_klipper.vision import candidates as C
from clp_klipper.vision.camera import CameraModel
from clp_klipper.vision.detect import detect
from clp_klipper.vision.pose import capture_pose
from clp_klipper.vision.register import _Scorer, register
from clp_klipper.vision.render import DefectSpec, Light, rect_loop, render_layer, synthetic_layer
from clp_klipper.vision.segment import outer_loops, ppm_at_layer, project_loops


def _frame(size_mm: float, defects, seed: int, colour: str = "grey"):
    cam = CameraModel.example()
    loops, strokes = synthetic_layer([((100 - size_mm / 2, 100 - size_mm / 2, 100 + size_mm / 2, 100 + size_mm / 2), [], "a")])
    z = 0.2
    pose = capture_pose((100 - size_mm / 2, 100 - size_mm / 2, 100 + size_mm / 2, 100 + size_mm / 2), z, cam)
    img, _ = render_layer(cam, pose, z, strokes, defects=defects, colour=colour, light=Light(), seed=seed)
    return img, loops, z, cam, pose


def _key(det):
    return (det.count, det.judged, det.quality, det.threshold, det.roi, det.mask_px,
            [(d.x_mm, d.y_mm, d.area_px, d.area_mm2, d.bbox_px) for d in det.defects],
            [(g.x_mm, g.y_mm, g.length_mm, g.width_mm) for g in det.gaps],
            None if det.registration is None else {k: v for k, v in det.registration.items() if k != "elapsed_ms"},
            None if det.labels is None else det.labels.tobytes())


def test_frames_in_turn_leave_no_trace():
    big = _frame(24.0, [DefectSpec(95.0, 98.0, 1.2), DefectSpec(104.0, 103.0, 0.8)], seed=3)
    small = _frame(12.0, [DefectSpec(101.0, 99.0, 1.0)], seed=4, colour="black")
    first = _key(detect(*big, keep_arrays=True))
    assert first[0] and first[0] >= 1                   # it finds something: the comparison means something
    detect(*small, keep_arrays=True)                     # another ROI size and content in between
    assert _key(detect(*big, keep_arrays=True)) == first


@pytest.mark.parametrize("seed", range(4))
def test_median_u8_is_numpys_median(seed):
    rng = np.random.default_rng(seed)
    for _ in range(300):
        h, w = (int(v) for v in rng.integers(1, 30, 2))
        img = rng.integers(0, 256, (h, w), dtype=np.uint8)
        if rng.random() < 0.5:
            img = (img // 50 * 50).astype(np.uint8)     # many ties
        m = (rng.random((h, w)) < rng.random()).astype(np.uint8) * (255 if rng.random() < 0.5 else 1)
        if not m.any():
            continue
        assert C.median_u8(img, m) == float(np.median(img[m > 0]))
        assert C.median_u8(img, m) == float(np.median(img.astype(np.float32)[m > 0]))


def test_batched_registration_probes_are_the_single_ones():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (120, 160), dtype=np.uint8)
    t = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    P = np.column_stack([80 + 40 * np.cos(t), 60 + 30 * np.sin(t)])
    N = np.column_stack([np.cos(t), np.sin(t)])
    sc = _Scorer(img, P, N, np.array([80.0, 60.0]), 1.0, 1.0, prescaled=True)
    grid = np.arange(-3, 4) * 2.0
    degs = [-3.0, -1.5, 0.0, 1.5, 3.0]
    for deg, g in zip(degs, sc.score_grids(grid, grid, degs)):
        one = sc.score_grid(grid, grid, deg)
        assert np.array_equal(g, one)
        # and the plain loop score_grid stood for before it was batched
        ref = np.array([[sc.score(dx, dy, deg) for dx in grid] for dy in grid])
        assert np.allclose(g, ref, rtol=1e-12, atol=1e-12)
    probes = [sc.P + k * sc.N for k in (-1.0, 0.0, 1.0)]
    for a, b in zip(sc._edges(probes, sc.N), (sc._edge(p, sc.N) for p in probes)):
        assert np.array_equal(a, b)


def test_register_given_the_projection_is_register():
    img, loops, z, cam, pose = _frame(20.0, [], seed=5)
    moved = [rect_loop(lp.points[:, 0].min() + 0.3, lp.points[:, 1].min() - 0.2,
                       lp.points[:, 0].max() + 0.3, lp.points[:, 1].max() - 0.2) for lp in loops]
    use = outer_loops(moved)
    a = register(img, moved, z, cam, pose)
    b = register(img, moved, z, cam, pose, contours=project_loops(use, z, cam, pose), px_per_mm=ppm_at_layer(use, z, cam, pose))
    fa, fb = a.to_dict(), b.to_dict()
    fa.pop("elapsed_ms")
    fb.pop("elapsed_ms")
    assert fa == fb and a.ok
