"""The layer renderer: deterministic, geometrically the camera model's, defects read dark."""
from __future__ import annotations

import math

import numpy as np
import pytest

from clp_klipper.vision.camera import CameraModel
from clp_klipper.vision.pose import capture_pose
from clp_klipper.vision.render import DefectSpec, Light, Strokes, filament, render_layer, synthetic_layer

CAM = CameraModel.example()
Z = 5.0
SHAPE = [((100, 90, 124, 110), [(108, 96, 116, 104)], "a")]


@pytest.fixture(scope="module")
def part():
    loops, strokes = synthetic_layer(SHAPE)
    return loops, strokes, capture_pose((100, 90, 124, 110), Z, CAM)


def test_same_seed_same_image_other_seed_other_image(part):
    _, st, pose = part
    a, ta = render_layer(CAM, pose, Z, st, defects=3, seed=4, light=Light(noise=3))
    b, tb = render_layer(CAM, pose, Z, st, defects=3, seed=4, light=Light(noise=3))
    c, tc = render_layer(CAM, pose, Z, st, defects=3, seed=5, light=Light(noise=3), full_frame=False)
    assert np.array_equal(a, b) and ta == tb
    assert not np.array_equal(a, c) and ta["defects"] != tc["defects"]
    assert a.shape == (2160, 3840, 3) and a.dtype == np.uint8


def test_truth_centroid_is_the_projection_and_defect_reads_dark(part):
    _, st, pose = part
    img, truth = render_layer(CAM, pose, Z, st, defects=[DefectSpec(104.0, 100.0, 2.0), DefectSpec(120.0, 93.0, 3.0, "gap")],
                              seed=1, light=Light(gradient=0, vignetting=0))
    gray = img.mean(axis=2)
    for t in truth["defects"]:
        u, v = CAM.project_xy(np.array([[t["x_mm"], t["y_mm"]]]), Z, pose)[0]
        assert t["centroid_px"] == pytest.approx([u, v], abs=0.01)
        centre = gray[int(v) - 3:int(v) + 4, int(u) - 3:int(u) + 4].mean()
        # normal extrusion 3 mm beside it
        u2, v2 = CAM.project_xy(np.array([[t["x_mm"], t["y_mm"] + 3.5]]), Z, pose)[0]
        around = gray[int(v2) - 10:int(v2) + 11, int(u2) - 10:int(u2) + 11].mean()
        assert centre < 0.5 * around
    # the part's hole (a chamber, not a defect) is dark bed, the wall is bright
    u, v = CAM.project_xy(np.array([[112.0, 100.0]]), Z, pose)[0]
    assert gray[int(v), int(u)] < 40


def test_line_width_from_extrusion():
    # 10 mm move, 0.2 mm layer, 1.75 mm filament: E for a 0.45 mm line by the rounded-rectangle section
    area = (0.45 - 0.2) * 0.2 + math.pi * 0.2 ** 2 / 4
    e = 10 * area / (math.pi * 0.875 ** 2)
    st = Strokes(np.array([0.0]), np.array([0.0]), np.array([10.0]), np.array([0.0]), np.array([e]))
    assert st.widths(0.2, 1.75, 0.4)[0] == pytest.approx(0.45, abs=1e-6)
    # rendered width: the bright band across the line measures ~0.45 mm at 35.8 px/mm
    pose = (5.0, 40.0, 1.0)
    img, _ = render_layer(CAM, pose, 0.0, st, light=Light(gradient=0, vignetting=0, noise=0, blur_px=0.5))
    u, v = CAM.project_xy(np.array([[5.0, 0.0]]), 0.0, pose)[0]
    col = img[int(v) - 30:int(v) + 31, int(u), 1].astype(float)
    bright = np.count_nonzero(col > 0.5 * (col.max() + col.min()))
    assert bright / 35.8 == pytest.approx(0.45, abs=0.08)


def test_colours_and_light(part):
    _, st, pose = part
    white, _ = render_layer(CAM, pose, Z, st, colour="white", seed=2, full_frame=False)
    black, _ = render_layer(CAM, pose, Z, st, colour="black", seed=2, full_frame=False)
    custom, _ = render_layer(CAM, pose, Z, st, colour="#ff0000", seed=2, full_frame=False)
    u, v = (int(round(c)) for c in CAM.project_xy(np.array([[103.0, 93.0]]), Z, pose)[0])
    assert white[v, u].mean() > 150 > 40 > black[v, u].mean()
    assert custom[v, u, 2] > 2 * custom[v, u, 0]             # red in BGR
    dim, _ = render_layer(CAM, pose, Z, st, colour="white", seed=2, light=Light(gain=0.5), full_frame=False)
    assert dim[v, u].mean() < 0.65 * white[v, u].mean()
    with pytest.raises(ValueError):
        filament("plaid")


def test_distortion_keeps_geometry(part):
    _, st, pose = part
    dist = [-0.15, 0.05, 0.0, 0.0, 0.0]
    img, truth = render_layer(CAM, pose, Z, st, defects=[DefectSpec(122.0, 108.0, 1.5)], distortion=dist, seed=3,
                              light=Light(gradient=0, vignetting=0))
    lens = CameraModel(CAM.image_size, CAM.camera_matrix, np.array(dist), CAM.T_camera_nozzle)
    u, v = lens.project_xy(np.array([[122.0, 108.0]]), Z, pose)[0]
    assert truth["defects"][0]["centroid_px"] == pytest.approx([u, v], abs=0.01)
    assert img[int(v), int(u)].mean() < 80                   # the hole is where the distorted model puts it


def test_random_defects_stay_inside_the_layer(part):
    loops, st, pose = part
    _, truth = render_layer(CAM, pose, Z, st, defects=6, defect_size=(0.4, 3.0), seed=8, full_frame=False)
    assert 3 <= len(truth["defects"]) <= 6
    for t in truth["defects"]:
        x, y, r = t["x_mm"], t["y_mm"], t["size_mm"] / 2
        assert 100 + r < x < 124 - r and 90 + r < y < 110 - r
        assert not (108 - r < x < 116 + r and 96 - r < y < 104 + r)   # not in the part's hole
    with pytest.raises(ValueError):
        render_layer(CAM, pose, Z, Strokes.of(np.zeros((0, 5))))


@pytest.mark.parametrize("g_mm", [0.05, 0.1, 0.2, 0.4])
def test_groove_sky_view_lies_between_the_crossed_string_bounds(g_mm):
    # A long groove g wide between lines h = 0.2 high with half-round flanks: the floor sees less
    # sky than between walls h/2 high at the edge and more than between walls h high
    # (crossed strings, (sqrt(g^2 + d^2) - d) / g), and a narrower groove sees less.
    from clp_klipper.vision.render import _Raster, _sky_view
    s, h, W = 40.0, 0.2, 400
    gp, lw = int(round(g_mm * s)), int(0.3 * s)
    wmap = np.zeros((200, W), np.uint8)
    for x in range(0, W, lw + gp):
        wmap[:, x:x + lw] = 30
    sky = _sky_view(wmap, wmap > 0, np.ones(wmap.shape, bool), _Raster(0, 0, s, W, 200), h)
    floor = wmap[50:150, 100:300] == 0
    mean = float(sky[50:150, 100:300][floor].mean())
    g = gp / s
    hi, lo = (math.hypot(g, h / 2) - h / 2) / g, (math.hypot(g, h) - h) / g
    assert lo < mean < hi, (lo, mean, hi)
    assert np.all(sky[wmap > 0] == 1.0)              # the lines themselves are not shadowed here


@pytest.mark.parametrize("colour", ["white", "red"])
def test_grooves_of_an_under_extruded_layer_read_dark(colour):
    # At half the extrusion the lines narrow and the layer below shows between them, in the
    # shadow of their flanks: the darkest 5 % of the layer reads well below its median,
    # as gaps between lines do on real photos (pores' floors 0.4-0.6 of their surroundings);
    # at the slicer's extrusion the layer keeps its ordinary texture. The melt creep closes joints,
    # not grooves along the lines (render._flow). `grooves=True`: the default renderer keeps the
    # old shading (every earlier figure stays comparable), and fails this test.
    loops, st = synthetic_layer([((100, 90, 124, 110), [], "a")])
    pose = capture_pose((100, 90, 124, 110), Z, CAM)
    (u0, v0), (u1, v1) = CAM.project_xy(np.array([[104.0, 94.0], [120.0, 106.0]]), Z, pose)
    sl = np.s_[int(min(v0, v1)):int(max(v0, v1)), int(min(u0, u1)):int(max(u0, u1))]
    ratio = {}
    for f in (1.0, 0.5):
        img, _ = render_layer(CAM, pose, Z, Strokes(st.x0, st.y0, st.x1, st.y1, st.e * f), below=st, colour=colour,
                              seed=2, light=Light(gradient=0, vignetting=0), grooves=True)
        g = img[sl].mean(axis=2)
        ratio[f] = np.percentile(g, 5) / np.median(g)
    assert ratio[1.0] > 0.75 and ratio[0.5] < 0.65, ratio
