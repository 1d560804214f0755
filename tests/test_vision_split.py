"""Scale-aware smoothing and the second look inside rejected dark regions (vision/detect.py),
on synthetic photos (data in, data out; the real-photo figures are in test_vision_real.py)."""
from __future__ import annotations

import cv2
import numpy as np

from clp_klipper.vision.candidates import open_px
from clp_klipper.vision.detect import DetectSettings, detect
from clp_klipper.vision.photo import frame_region, photo_camera, region_loops


def _judge(img, ppm, settings=None):
    h, w = img.shape[:2]
    cam, pose, z = photo_camera(w, h, ppm)
    loops = region_loops(frame_region((w, h)), (w, h), ppm)
    # min_sharpness: these synthetic surfaces have few sharp edges; the frame check is not under test
    return detect(img, loops, z, cam, pose, settings or DetectSettings(min_sharpness=1.0), keep_arrays=True, register=False)


def _surface(h, w, seed=1, pitch_px=10):
    """A bright layer with ridges every `pitch_px` and a little noise (a line texture)."""
    rng = np.random.default_rng(seed)
    yy = np.arange(h, dtype=np.float32)[:, None]
    img = 185 + 10 * np.cos(2 * np.pi * yy / pitch_px) + rng.normal(0, 3, (h, w))
    ys, xs = rng.integers(0, h, 120), rng.integers(0, w, 120)
    img[ys, xs] = 250                                   # small sharp glints: a sharp photo
    return np.repeat(np.clip(img, 0, 255)[..., None], 3, axis=2).astype(np.uint8)


def test_open_kernel_is_scale_aware():
    assert open_px(0.16, 35.8) == 5          # the head camera: unchanged
    assert open_px(0.16, 25.0) == 5
    assert open_px(0.16, 14.3) == 0          # 2.3 px: a 3 px closing would fill 0.3 mm dots


def test_a_small_dot_survives_at_a_low_scale():
    """A 0.3 mm dot at 14.3 px/mm (4 px across, a 2 px core): a hole, as fig1A's corner dot."""
    ppm = 14.3
    img = _surface(200, 200, pitch_px=6)
    cv2.circle(img, (100, 100), 2, (70, 70, 70), -1, cv2.LINE_AA)
    det = _judge(img, ppm)
    assert det.judged
    assert any(abs(d.centroid_px[0] - 100) < 3 and abs(d.centroid_px[1] - 100) < 3 for d in det.defects), det.to_dict()
    clean = _judge(_surface(200, 200, pitch_px=6), ppm)
    assert clean.count == 0, clean.to_dict()


def _pore_beside_a_dark_zone(seed=3):
    """A sharp dark pore touching a wide, soft dark zone (the out-of-focus side of a frame)."""
    h, w = 320, 320
    img = _surface(h, w, seed).astype(np.float32)
    xx = np.arange(w, dtype=np.float32)[None, :]
    shade = 1.0 - 0.65 / (1.0 + np.exp(-(xx - 250) / 6.0))          # soft edge 250 px in, dark beyond
    img *= shade[..., None]
    pore = np.zeros((h, w), np.uint8)
    cv2.ellipse(pore, (232, 160), (16, 7), 0, 0, 360, 255, -1, cv2.LINE_AA)
    a = pore.astype(np.float32)[..., None] / 255.0
    img = img * (1 - a) + 40.0 * a
    return np.clip(img, 0, 255).astype(np.uint8), (232, 160)


def test_a_pore_merged_with_a_soft_dark_zone_is_found():
    img, (px, py) = _pore_beside_a_dark_zone()
    det = _judge(img, 25.0)
    hit = [d for d in det.defects if abs(d.centroid_px[0] - px) < 10 and abs(d.centroid_px[1] - py) < 8]
    hit += [g for g in det.gaps if abs(g.centroid_px[0] - px) < 10 and abs(g.centroid_px[1] - py) < 8]
    assert hit, det.to_dict()
    # without the second look, the pore goes down with the dark zone it touches
    off = _judge(img, 25.0, DetectSettings(split_mm=0, min_sharpness=1.0))
    assert not [d for d in off.defects if abs(d.centroid_px[0] - px) < 10 and abs(d.centroid_px[1] - py) < 8]
    # the dark zone itself is not a defect
    assert all(d.centroid_px[0] < 245 for d in det.defects), det.to_dict()


def test_the_soft_dark_zone_alone_gives_nothing():
    img, _ = _pore_beside_a_dark_zone()
    h, w = img.shape[:2]
    plain = _surface(h, w, 3).astype(np.float32)
    xx = np.arange(w, dtype=np.float32)[None, :]
    plain *= (1.0 - 0.65 / (1.0 + np.exp(-(xx - 250) / 6.0)))[..., None]
    det = _judge(np.clip(plain, 0, 255).astype(np.uint8), 25.0)
    assert det.judged and det.count == 0, det.to_dict()


def test_the_new_settings_are_checked():
    import pytest

    for bad in (dict(split_mm=-1), dict(texture_mm=9), dict(texture_rough=-0.5), dict(pit_enclosed=1.5),
                dict(pit_enclosed=-0.1)):
        with pytest.raises(ValueError):
            DetectSettings(**bad)


def test_a_glint_across_a_pore_does_not_split_it():
    """A long pore whose middle is fainter (not dark enough for a core, well darker than the
    layer) and carries a glint is one hole, not two; without joining it is two."""
    ppm = 25.0
    img = _surface(240, 240)
    cv2.ellipse(img, (120, 120), (45, 7), 30, 0, 360, (70, 70, 70), -1, cv2.LINE_AA)
    cv2.ellipse(img, (120, 120), (20, 8), 30, 0, 360, (140, 140, 140), -1, cv2.LINE_AA)   # the fainter middle
    cv2.circle(img, (120, 120), 2, (255, 255, 255), -1)                                   # a glint on it
    one = _judge(img, ppm)
    assert one.judged and len(one.defects) + len(one.gaps) == 1, ([d.centroid_px for d in one.defects], one.gaps)
    apart = _judge(img, ppm, DetectSettings(min_sharpness=1.0, join=False))
    assert len(apart.defects) + len(apart.gaps) == 2, (apart.defects, apart.gaps)


def test_two_pores_side_by_side_stay_two():
    """Two pores 0.4 mm apart on a bright layer: nothing dark joins them, so they are two."""
    ppm = 25.0
    img = _surface(200, 200)
    cv2.ellipse(img, (80, 100), (14, 8), 0, 0, 360, (70, 70, 70), -1, cv2.LINE_AA)
    cv2.ellipse(img, (118, 100), (14, 8), 0, 0, 360, (70, 70, 70), -1, cv2.LINE_AA)
    det = _judge(img, ppm)
    assert det.judged and len(det.defects) == 2, [d.centroid_px for d in det.defects]



def test_noise_on_a_dark_layer_joins_nothing():
    """Black filament (layer 52 of the renderer benchmark's sequence, 4 defects): the sensor's
    noise on a dark layer is no glint, so no two defects are joined through it (a version
    that took 20 % of a level of ~30 as a glint joined two there)."""
    from clp_klipper.bench.vision import Tally, bellows_file, sparse_moves
    from clp_klipper.gcode.moves import layer_moves
    from clp_klipper.vision.camera import CameraModel
    from clp_klipper.vision.pose import capture_pose
    from clp_klipper.vision.render import COLOURS, Light, render_layer

    pf, seed = bellows_file(0.2), 2024
    rng = np.random.default_rng(seed)
    solid = [L.index for L in pf.layers[1:] if not sparse_moves(layer_moves(pf, L))]
    for n in range(66):                                  # the benchmark's draws up to its 66th layer
        idx = int(solid[int(rng.integers(len(solid)))])
        light, count = Light.random(rng), int(rng.integers(0, 6))
    assert (n, idx, list(COLOURS)[n % len(COLOURS)]) == (65, 52, "black")
    cam = CameraModel.example()                          # n % 4 == 1: the benchmark's plain camera
    lay = pf.layer(idx)
    pose = capture_pose(lay.bbox, lay.z, cam)
    img, truth = render_layer(cam, pose, lay.z, layer_moves(pf, lay), below=layer_moves(pf, pf.layer(idx - 1)),
                              height=lay.height, defects=count, colour="black", light=light, seed=seed + n)
    found = {}
    for join in (True, False):
        t = Tally()
        t.add(detect(img, lay.loops, lay.z, cam, pose, DetectSettings(join=join)), truth["defects"], truth["voids"])
        found[join] = (t.recall, t.precision)
    assert found[True] == found[False] == (1.0, 1.0), found


def _pit(img, centre, wall=120, glint_r=4):
    """A pit 0.64 mm across (16 px at 25 px/mm): its wall in shadow (0.65 of the layer) and a
    glint on its floor 0.36 mm across, leaving a wall 4 px (0.16 mm) wide: a thin dark ring."""
    cv2.circle(img, centre, 8, (wall,) * 3, -1, cv2.LINE_AA)
    cv2.circle(img, (centre[0] + 1, centre[1] + 1), glint_r, (250,) * 3, -1, cv2.LINE_AA)
    return img


def test_a_pit_with_a_glint_on_its_floor_is_one_hole():
    """The glint opening leaves such a pit a thin dark ring around a mid-grey floor, which the
    valley closing takes for a line valley; the enclosed glint is the pit's floor (_fill_pits)."""
    for seed in (1, 4):
        img = _pit(_surface(200, 200, seed=seed), (100, 100))
        det = _judge(img, 25.0)
        hits = [d for d in det.defects + det.gaps if abs(d.centroid_px[0] - 100) < 6 and abs(d.centroid_px[1] - 100) < 6]
        assert len(hits) == 1 and len(det.defects) + len(det.gaps) == 1, det.to_dict()
        off = _judge(img, 25.0, DetectSettings(min_sharpness=1.0, pit_enclosed=0))
        assert off.count == 0, off.to_dict()        # the glint hides it without


def test_only_a_glint_inside_a_rim_is_taken_for_a_pit_floor():
    """_fill_pits on a flat layer (ratio 1.0) at 25 px/mm: a round glint inside a pit's
    shadowed wall, with the layer beyond, is the pit's floor (it takes the wall's level); a
    streak inside an elongated pit (a line's highlight), a glint amid a wide dark zone (no
    rim) and a glint on the layer are left as the glint opening made them."""
    import clp_klipper.vision.detect as D

    def pit(img, c, axes):
        cv2.ellipse(img, c, axes, 0, 0, 360, 170, -1)                          # the floor where it is lit
        cv2.ellipse(img, c, axes, 0, 45, 315, 110, -1)                         # the shadowed wall, 3/4 round
        cv2.ellipse(img, c, (axes[0] - 4, axes[1] - 4), 0, 0, 360, 250, -1)    # a glint on the floor

    k_g = 9                                          # glint_mm 0.36 at 25 px/mm
    look0 = np.full((160, 400), 200, np.uint8)
    pit(look0, (50, 80), (8, 8))
    pit(look0, (150, 80), (24, 6))                   # its glint a streak 5x as long as wide
    look0[40:120, 230:310] = 110                     # a wide dark zone ...
    cv2.circle(look0, (270, 80), 4, 250, -1)         # ... with a glint amid it
    cv2.circle(look0, (360, 80), 4, 250, -1)         # a glint on the layer
    look = cv2.morphologyEx(look0, cv2.MORPH_OPEN, np.ones((k_g, k_g), np.uint8))
    r8 = cv2.multiply(look, np.full(look.shape, 128 / 200, np.float32), dtype=cv2.CV_8U)
    mask = np.full(look.shape, 255, np.uint8)
    wall = round(110 * 128 / 200)
    out = D._fill_pits(r8, look, look0, k_g, 1.0, mask, DetectSettings())
    floor = np.s_[75:86, 45:56]
    assert r8[floor].max() > wall + 20 and out[floor].max() <= wall + 1, (r8[floor], out[floor])
    assert np.array_equal(out[:, 100:], r8[:, 100:]), np.argwhere(out[:, 100:] != r8[:, 100:])[:5] + (0, 100)
    streak, D.PIT_STREAK = D.PIT_STREAK, 1e9
    try:                                             # the shape test is what leaves the streak alone
        assert not np.array_equal(D._fill_pits(r8, look, look0, k_g, 1.0, mask, DetectSettings())[:, 100:200], r8[:, 100:200])
    finally:
        D.PIT_STREAK = streak
