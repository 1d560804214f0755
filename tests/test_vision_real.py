"""Detection on real photos of printed layers (../shared/real-photos beside the clone).

The floors below sit under the figures `clp bench --only vision-real` measures (docs/vision.md):
they catch a regression, they are not the targets (which the method does not reach yet)."""
from __future__ import annotations

import json
import math
import os

import cv2
import numpy as np
import pytest

from clp_klipper.bench import vision_real as V
from clp_klipper.cli import main
from clp_klipper.vision.detect import DetectSettings, detect
from clp_klipper.vision.photo import frame_region, photo_camera, region_loops

ROOT = V.photos_dir()


@pytest.fixture(scope="module")
def root():
    if ROOT is None:
        msg = "the real photos are not here: put shared/real-photos beside the clone (../shared) or set CLP_REAL_PHOTOS"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return ROOT


def _frame_detect(img, ppm=V.PORES_PX_PER_MM, settings=None):
    h, w = img.shape[:2]
    cam, pose, z = photo_camera(w, h, ppm)
    return detect(img, region_loops(frame_region((w, h)), (w, h), ppm), z, cam, pose, settings,
                  keep_arrays=True, register=False)


def _pores(root, n):
    img = cv2.imread(str(root / "pores" / f"sample_{n}_raw.jpg"))
    truth = cv2.imread(str(root / "pores" / f"sample_{n}_pores.png"), cv2.IMREAD_GRAYSCALE)
    return img, truth


def test_real_pores_against_the_authors_masks(root):
    found = truth = fa = 0
    for n in V.PORES:
        r = V.pores_case(root, n)
        assert r["judged"], r
        found, truth, fa = found + r["found"], truth + r["truth"], fa + r["false_alarms"]
    assert truth == 27                                    # 15 + 3 + 9 outlined pores
    assert found / truth >= 0.70, (found, truth)          # measured 25 of 27 (0.93; 24 before the scenery, 23 before ring_low)
    assert found / (found + fa) >= 0.80, (found, fa)      # measured 0.93 (2 false alarms)


def _inner_false_alarms(root, n, settings=None) -> int:
    """False alarms (holes and gaps by their centre, outside every pore mask, grown 2 px) more
    than 1 mm inside the frame's edge."""
    img, truth = _pores(root, n)
    det = _frame_detect(img, settings=settings)
    pore = cv2.dilate((truth > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    h, w = truth.shape
    e = V.PORES_PX_PER_MM
    pts = [d.centroid_px for d in det.defects] + [g.centroid_px for g in det.gaps]
    return sum(1 for x, y in pts if e <= x < w - e and e <= y < h - e and not pore[int(round(y)), int(round(x))])


def test_a_glittery_zone_is_texture_not_pores(root):
    """Sample 3 is glittery all over: its dark spots between glints are rough at the mm scale
    (the neighbourhood test, texture_mm), and give no false alarm; without that test they do.
    (Within 1 mm of the frame's edge, judged too since the layer runs on past it, sample 3 has
    one: a pore merged with the dark strip along the edge into a gap, docs/vision.md.)"""
    assert _inner_false_alarms(root, 3) == 0
    assert _inner_false_alarms(root, 3, DetectSettings(texture_mm=0)) >= 1


def test_the_same_pores_at_40_and_60_px_per_mm(root):
    def recall(ppm):
        f = t = 0
        for n in V.PORES:
            r = V.pores_case(root, n, scale=ppm / V.PORES_PX_PER_MM)
            f, t = f + r["found"], t + r["truth"]
        return f / t

    native = recall(V.PORES_PX_PER_MM)
    for ppm in (40.0, 60.0):
        assert abs(recall(ppm) - native) <= 0.05, ppm


def _pieces(det, shape, pore: np.ndarray) -> int:
    """How many detections (holes and gaps, by their pixels) lie in this pore's mask."""
    labels = V.full_labels(det, shape)
    return len(set(np.unique(labels[pore])) - {0})


def _score(det, shape, truth) -> dict:
    return V.score_masks(V.full_labels(det, shape), len(det.defects) + len(det.gaps), truth,
                         centroids=[x.centroid_px for x in det.defects + det.gaps])


def test_a_gap_is_scored_by_the_pixels_it_covers(root):
    """The issue's rule for every detection, gaps too: a gap that covers >= 30 % of a pore finds
    it even where its centre (of a long, bent piece) falls outside the pore's mask."""
    img, truth = _pores(root, 1)
    det = _frame_detect(img)
    assert det.gaps and det.gap_labels is not None
    lab = V.full_labels(det, img.shape)
    n_d = len(det.defects)
    for j, g in enumerate(det.gaps):
        pix = lab == n_d + j + 1
        assert pix.any(), j                              # every gap has its pixels in the label image
        x, y, w, h = g.bbox_px
        ys, xs = np.nonzero(pix)
        assert xs.min() >= x and ys.min() >= y and xs.max() < x + w and ys.max() < y + h
    # a synthetic truth: one pore under the first gap's pixels only, its centre moved off it
    t = np.zeros(img.shape[:2], np.uint8)
    t[lab == n_d + 1] = 255
    r = V.score_masks(lab, n_d + len(det.gaps), t, centroids=[(-5.0, -5.0)] * (n_d + len(det.gaps)))
    assert r["found"] == 1, r


def test_a_glint_inside_a_pore_neither_splits_nor_hides_it(root):
    img, truth = _pores(root, 1)
    base = _frame_detect(img)
    n, lab, st, cen = cv2.connectedComponentsWithStats((truth > 0).astype(np.uint8))
    # big pores whose centre lies inside them (not the crescents)
    big = [i for i in range(1, n) if st[i, cv2.CC_STAT_AREA] > 800 and lab[int(round(cen[i][1])), int(round(cen[i][0]))] == i]
    glinted = img.copy()
    for i in big:                                          # a saturated 7x7 px (0.28 mm) speck at each big pore's centre
        x, y = (int(round(v)) for v in cen[i])
        glinted[y - 3:y + 4, x - 3:x + 4] = 255
    det = _frame_detect(glinted)
    checked = 0
    for i in big:
        n0 = _pieces(base, img.shape, lab == i)
        if n0 == 0:
            continue                                       # missed without the glint too
        n1 = _pieces(det, img.shape, lab == i)
        assert 1 <= n1 <= n0, (i, n0, n1)                  # still found, in no more pieces than before
        checked += 1
    assert checked >= 4
    assert abs(det.count - base.count) <= 1


def test_saturated_specks_alone_never_count(root):
    img, truth = _pores(root, 1)
    base = _frame_detect(img)
    rng = np.random.default_rng(1)
    spec = img.copy()
    clean = (cv2.dilate((truth > 0).astype(np.uint8), np.ones((41, 41), np.uint8)) == 0)
    ys, xs = np.nonzero(clean[20:-20, 20:-20])
    for k in rng.choice(len(xs), 60, replace=False):
        y, x = ys[k] + 20, xs[k] + 20
        spec[y - 1:y + 2, x - 1:x + 2] = 255
    det = _frame_detect(spec)
    assert det.count <= base.count + 1, (det.count, base.count)


def test_vignetting_and_side_light_do_not_make_defects(root):
    img, truth = _pores(root, 4)
    base = _score(_frame_detect(img), img.shape, truth)
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / (0.5 * (w * w + h * h) / 2)
    field = (1.0 - 0.55 * r2) * (0.7 + 0.5 * xx / w)       # strong vignetting and light from the right
    dim = np.clip(img.astype(np.float32) * field[:, :, None], 0, 255).astype(np.uint8)
    d2 = _frame_detect(dim)
    r = _score(d2, img.shape, truth)
    assert r["false_alarms"] <= base["false_alarms"] + 1, (r, base)
    assert r["found"] >= base["found"] - 1, (r, base)


def test_fig1A_outline_moved_is_registered_and_raises_no_false_alarm(root):
    offs = [(0.5 * math.cos(a), 0.5 * math.sin(a), 0.0) for a in np.arange(8) * math.pi / 4] + [(0, 0, 1.0), (0, 0, -1.0)]
    plain_fa = 0
    for dx, dy, deg in offs:
        r = V.fig1A_case(root, None, dx, dy, deg, register=True)
        assert r["judged"], r
        assert r["false_alarms"] == 0, (dx, dy, deg, r)
        assert r["found"] == 2, (dx, dy, deg, r)         # both marked defects, the 0.3 mm corner dot too
        assert r["registration"]["ok"]
        plain_fa += V.fig1A_case(root, None, dx, dy, deg)["false_alarms"]
    assert plain_fa > 10            # without registration the offset band reads as defects


def test_fig1A_auto_mode_finds_both_marked_defects(root):
    """The corner dot is 0.3 mm (4 px at 14.3 px/mm): the valley closing must not fill it."""
    r = V.fig1A_case(root)
    assert r["truth"] == 2 and r["found"] == 2 and r["false_alarms"] == 0, r
    r = V.fig1A_case(root, register=True)
    assert r["found"] == 2 and r["false_alarms"] == 0, r


def test_fig1A_fixed_mode_finds_both_marked_defects(root):
    r = V.fig1A_case(root, DetectSettings(mode="fixed"))
    assert r["truth"] == 2 and r["found"] == 2 and r["false_alarms"] == 0


def test_clean_real_first_layer_against_its_own_gcode(root):
    r = V.first_layer_case(root)
    assert r["judged"], r
    assert r["false_alarms"] == 0
    assert 4.5 < r["placement"]["px_per_mm"] < 7.0          # the phone photo's scale, found by the silhouette fit


def test_gaps_that_show_the_bed_on_the_real_first_layer(root):
    """Gaps of the bed's own colour painted into the clean phone photo (our painting on a real
    photo): the light-blue bed is only ~19 % darker in gray than the green layer, so gray alone
    finds none; the colour pass finds them and nothing else."""
    for wpx in (2, 4):
        r = V.first_layer_painted_case(root, wpx)
        assert r["judged"] and r["truth"] == 4, r
        assert r["found"] == 4 and r["false_alarms"] == 0, r
    r = V.first_layer_painted_case(root, 3, DetectSettings(bed_chroma=0))
    assert r["found"] == 0, r


@pytest.mark.parametrize("variant", ["jpeg85", "jpeg60", "blur1", "gamma1.25"])
def test_the_real_first_layer_as_another_camera_would_send_it(root, variant):
    """The phone photo through JPEG, a little defocus or another tone curve is still judged,
    clean, and its painted bed-coloured gaps are found. Before the fit's 5 px displacement floor
    (at 5.6 px/mm, 0.5 mm is within an edge's own spread) JPEG 85 and the blur were refused as
    "not registered", and before the margin's 2 px floor the darker tone curve gave 3 false
    alarms on the wall's edge."""
    fn = V.VARIANTS[variant]
    fl = V.first_layer_inputs(root)
    det = detect(fn(fl["img"]), fl["loops"], fl["z"], fl["cam"], fl["pose"], register=True)
    assert det.judged, det.quality
    assert det.count == 0, det.to_dict()
    img, truth = V.paint_bed_gaps(fl, 3)
    det = detect(fn(img), fl["loops"], fl["z"], fl["cam"], fl["pose"], register=True, keep_arrays=True)
    assert det.judged, det.quality
    r = V.score_masks(V.full_labels(det, img.shape), len(det.defects) + len(det.gaps), truth,
                      centroids=[d.centroid_px for d in det.defects + det.gaps])
    assert r["found"] == 4 and r["false_alarms"] == 0, r


@pytest.mark.parametrize("dx,dy,deg", [(4.0, 0.0, 0.0), (0.0, -4.0, 0.0), (6.0, 6.0, 0.0), (0.0, 0.0, 8.0)])
def test_the_real_first_layer_with_a_wrong_pose_is_not_judged(root, dx, dy, deg):
    """Beyond the search (1.5 mm, 3 degrees) no pose fits: refused, also through JPEG (the
    fit's larger displacement at a low scale must not let a wrong pose through)."""
    fl = V.first_layer_inputs(root)
    loops = V.transform_loops(fl["loops"], dx, dy, deg)
    for img in (fl["img"], V.VARIANTS["jpeg60"](fl["img"])):
        det = detect(img, loops, fl["z"], fl["cam"], fl["pose"], register=True)
        assert not det.judged and det.count is None and "not registered" in det.quality, det.registration


# ---- bad input: a clear verdict, never a count ---------------------------------------------
@pytest.mark.parametrize("kind", ["black", "overexposed", "blurred"])
def test_bad_photos_are_not_judged(root, kind, tmp_path, capsys):
    img, _ = _pores(root, 1)
    if kind == "black":
        bad = (img // 40).astype(np.uint8)
    elif kind == "overexposed":
        bad = np.clip(img.astype(np.int32) * 4, 0, 255).astype(np.uint8)
    else:
        bad = cv2.GaussianBlur(img, (0, 0), 9)
    p = str(tmp_path / f"{kind}.png")
    cv2.imwrite(p, bad)
    capsys.readouterr()
    rc = main(["detect", p, "--px-per-mm", "25", "--region", "frame", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 3 and out["judged"] is False and out["count"] is None
    assert {"black": "black", "overexposed": "overexposed", "blurred": "blurred"}[kind] in out["quality"], out["quality"]


def test_photo_smaller_than_the_outline_is_not_judged(root, tmp_path, capsys):
    img = cv2.imread(str(root / "first-layer" / "first_layer_1920x1080.png"))
    small = cv2.resize(img, (160, 90), interpolation=cv2.INTER_AREA)
    p = str(tmp_path / "small.png")
    cv2.imwrite(p, small)
    capsys.readouterr()
    rc = main(["detect", p, "--gcode", str(root / "first-layer" / "android_original.gcode"), "--layer", "2",
               "--register", "--px-per-mm", "5.6", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 3 and out["judged"] is False and out["count"] is None, out


def test_photo_mode_region_polygon_and_frame_agree_on_a_pore(root, capsys):
    img_path = str(root / "pores" / "sample_4_raw.jpg")
    capsys.readouterr()
    assert main(["detect", img_path, "--px-per-mm", "25", "--region", "frame", "--json"]) == 0
    whole = json.loads(capsys.readouterr().out)
    assert main(["detect", img_path, "--px-per-mm", "25", "--region", "330,290 590,290 590,630 330,630", "--json"]) == 0
    part = json.loads(capsys.readouterr().out)
    assert part["judged"] and part["count"] >= 1
    inside = [d for d in whole["defects"] if 370 < d["centroid_px"][0] < 550 and 330 < d["centroid_px"][1] < 560]
    assert inside
    for d in inside:                 # what the whole frame finds inside the polygon, the polygon finds too
        assert any(math.hypot(d["centroid_px"][0] - e["centroid_px"][0], d["centroid_px"][1] - e["centroid_px"][1]) < 4
                   for e in part["defects"]), (d, part["defects"])


def test_a_long_glinting_pore_is_one_detection(root):
    """Sample 1's long curved pore (glints and a fainter stretch along it) is one detection with
    the pieces joined, three without (one hit, two false alarms)."""
    img, truth = _pores(root, 1)
    n, lab, st, _ = cv2.connectedComponentsWithStats((truth > 0).astype(np.uint8))
    i = max(range(1, n), key=lambda k: st[k, cv2.CC_STAT_WIDTH] * st[k, cv2.CC_STAT_HEIGHT] / st[k, cv2.CC_STAT_AREA])
    assert _pieces(_frame_detect(img), img.shape, lab == i) == 1
    assert _pieces(_frame_detect(img, settings=DetectSettings(join=False)), img.shape, lab == i) >= 2


def test_a_pore_beside_a_bright_streak_is_kept_by_the_rings_dark_side(root):
    """Sample 4's long pore at (36, 274) has a specular streak in its ring: the ring's std over
    its median reads 0.33 (rough, over ring_cov), but its dark side is quiet and the pore lies
    more than 3.3 of its sigmas below it (ring_low, 0.3). Without that rule it is lost."""
    img, truth = _pores(root, 4)
    n, lab = cv2.connectedComponents((truth > 0).astype(np.uint8))
    pore = lab == lab[274, 36]

    def hit(settings=None):
        det = _frame_detect(img, settings=settings)
        labels = V.full_labels(det, img.shape)
        return bool(np.any(labels[pore] > 0))

    assert hit()
    assert not hit(DetectSettings(ring_low=0))
    with pytest.raises(ValueError):
        DetectSettings(ring_low=-0.1)


def test_a_pore_beside_the_tools_dark_band_is_judged_on_the_layer_around_it(root, monkeypatch):
    """Sample 1's pore at (531, 12) lies beside the defocused tool's dark band at the frame's
    edge. The band, a dark region many times the pore's size and smooth inside, is scenery,
    not layer: the pore's ring leaves it out and the pore is found. With the band in its ring
    (std / median 0.31) it is rejected; a rough dark zone of the layer is never left out."""
    from clp_klipper.vision import candidates as C

    img, truth = _pores(root, 1)
    n, lab = cv2.connectedComponents((truth > 0).astype(np.uint8))
    pore = lab == lab[14, 531]
    assert pore.sum() > 100

    def hit():
        return bool(np.any(V.full_labels(_frame_detect(img), img.shape)[pore] > 0))

    assert hit()
    monkeypatch.setattr(C, "SCENE_TIMES", 1e9)           # nothing is scenery
    assert not hit()


def test_the_real_pore_photos_are_not_under_extruded(root, capsys):
    """Where lines stand out of a photo's spectrum (sample 4's, 0.45 mm apart; samples 1 and 3
    are too glittery for their period to stand twice over noise's), its grooves read 0.06, under
    the 0.25 cut-off, at every scale; no photo is flagged. `--lines none` leaves the test out."""
    read = 0
    for n in V.PORES:
        for scale in (1.0, 2.4):
            r = V.pores_case(root, n, scale=scale)
            assert not r["grooved"], r
            if r["line_pitch_mm"] is not None:
                read += 1
                assert 0.4 < r["line_pitch_mm"] < 0.65 and r["groove_depth"] < 0.21, r
    assert read >= 2
    img_path = str(root / "pores" / "sample_4_raw.jpg")
    capsys.readouterr()
    assert main(["detect", img_path, "--px-per-mm", "25", "--region", "frame", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["underextrusion"]["flagged"] is False and out["photo_lines"]["pitch_mm"] > 0.4
    g = V.fig1A_grooves(root)                       # the paper's head-camera layer, inside its outline
    assert not g["fig1A_grooved"], g
    assert main(["detect", img_path, "--px-per-mm", "25", "--region", "frame", "--lines", "none", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert "underextrusion" not in out and "photo_lines" not in out


def test_real_pores_underexposed_few_false_alarms(root):
    """The pore photos at a quarter of their exposure (layer medians 23-37 gray: a dark layer, as
    black filament gives): a dark layer's ring is judged by its low side against the candidate's
    depth, so the glittery zones' dark spots stay texture. Measured 19 of 27 pores, 3 false
    alarms (before the dark-layer rule: 21, 16)."""
    found = fa = 0
    for n in V.PORES:
        img, truth = _pores(root, n)
        dim = (img.astype(np.float32) * 0.25).astype(np.uint8)
        det = _frame_detect(dim)
        assert det.judged and det.brightness["median"] < 64, det.quality
        r = V.score_masks(V.full_labels(det, dim.shape), len(det.defects) + len(det.gaps), truth,
                          centroids=[d.centroid_px for d in det.defects + det.gaps])
        found, fa = found + r["found"], fa + r["false_alarms"]
    assert found >= 15, found
    assert fa <= 6, fa
