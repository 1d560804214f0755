"""Detection measured on real photos (`clp bench --only vision-real`).

Per photo of ../shared/real-photos (beside the clone; or $CLP_REAL_PHOTOS):

    pores/sample_N       the dataset authors' pore masks; the frame as the layer at ~25 px/mm:
                         pores_found_N / pores_N / false_alarms_N, and the same at 40 and
                         60 px/mm (the photo resampled, its true scale given)
    paper/fig1A          the head camera's layer photo with its traced outline: the two marked
                         defects found and false alarms; again with the outline shifted 0.5 mm
                         in 8 directions and turned by +-1 degree (registration on)
    first-layer          a clean real first layer against its own G-code (coarse silhouette fit,
                         then registration): false alarms (should be 0); and with 4 gaps of the
                         bed's colour painted inside the part, 2, 3 and 4 px wide (our painting
                         on the real photo): first_layer_painted_Npx_found / _false_alarms
    renderer pose error  our renderer with 0.5 mm / 1 degree of injected pose error: recall /
                         precision without and with registration, and the registration residual
    stats_*              image statistics of the real photos and of our renderer (image_stats)

A pore is found when a detection covers >= 30 % of its mask or has its centroid inside it; a
pore split into several detections is one hit plus false alarms; every other detection is a
false alarm.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import cv2
import numpy as np

NAME = "vision-real"

PORES = (1, 3, 4)
PORES_PX_PER_MM = 25.0     # the README: ridges every ~10-12 px at a 0.4-0.45 mm line pitch
FIG1A_PX_PER_MM = 14.3


def photos_dir() -> Path | None:
    env = os.environ.get("CLP_REAL_PHOTOS")
    cands = [Path(env)] if env else []
    here = Path(__file__).resolve().parents[2]
    cands += [here.parent / "shared" / "real-photos", here / "shared" / "real-photos"]
    for c in cands:
        if (c / "README.md").is_file():
            return c
    return None


# ---- scoring --------------------------------------------------------------
def score_masks(labels: np.ndarray | None, n_det: int, truth: np.ndarray, cover: float = 0.3,
                centroids: list | None = None, points: list | None = None) -> dict:
    """Hits / false alarms of detections (label image, full frame, k+1 = detection k) against a
    truth mask (full frame, >0 = defect, each 8-connected blob one defect). `points`: more
    detections known by their centroid only (the gaps along the lines)."""
    nt, tl = cv2.connectedComponents((truth > 0).astype(np.uint8), connectivity=8)
    nt -= 1
    hit = np.zeros(nt + 1, bool)
    fa = 0
    for cx, cy in points or []:
        xi, yi = int(round(cx)), int(round(cy))
        j = int(tl[yi, xi]) if 0 <= yi < tl.shape[0] and 0 <= xi < tl.shape[1] else 0
        if j and not hit[j]:
            hit[j] = True
        else:
            fa += 1
    for k in range(1, n_det + 1):
        pix = labels == k
        a = int(pix.sum())
        covered = np.bincount(tl[pix], minlength=nt + 1) if a else np.zeros(nt + 1, int)
        sizes = np.bincount(tl.ravel(), minlength=nt + 1)
        ok = set(int(j) for j in np.nonzero(covered[1:] >= cover * sizes[1:])[0] + 1)
        if centroids is not None:
            cx, cy = centroids[k - 1]
            xi, yi = int(round(cx)), int(round(cy))
            if 0 <= yi < tl.shape[0] and 0 <= xi < tl.shape[1] and tl[yi, xi] > 0:
                ok.add(int(tl[yi, xi]))
        fresh = [j for j in ok if not hit[j]]
        if fresh:
            hit[fresh[0]] = True
        else:
            fa += 1
    found = int(hit[1:].sum())
    return {"truth": nt, "found": found, "false_alarms": fa,
            "recall": round(found / nt, 3) if nt else 1.0,
            "precision": round(found / (found + fa), 3) if found + fa else 1.0}


def full_labels(det, shape) -> np.ndarray:
    """The full-frame label image of every detection: k+1 = defects[k], then the gaps after
    them (len(defects) + j + 1 = gaps[j]), so a gap is scored by what it covers too."""
    out = np.zeros(shape[:2], np.int32)
    if det.roi[2] > det.roi[0]:
        x0, y0, x1, y1 = det.roi
        if det.labels is not None:
            out[y0:y1, x0:x1] = det.labels
        gl = getattr(det, "gap_labels", None)
        if gl is not None:
            sel = gl > 0
            out[y0:y1, x0:x1][sel] = gl[sel] + len(det.defects)
    return out


# ---- cases ----------------------------------------------------------------
def pores_case(root: Path, n: int, scale: float = 1.0, settings=None, alter=None) -> dict:
    """One pore photo judged as a region (the whole frame) and scored against its mask.
    `alter(img, truth) -> (img, truth)`: the photo changed first (VARIANTS, turns)."""
    from ..vision.detect import detect
    from ..vision.grooves import photo_lines
    from ..vision.photo import frame_region, photo_camera, region_loops

    img = cv2.imread(str(root / "pores" / f"sample_{n}_raw.jpg"), cv2.IMREAD_COLOR)
    truth = cv2.imread(str(root / "pores" / f"sample_{n}_pores.png"), cv2.IMREAD_GRAYSCALE)
    if img is None or truth is None:
        raise FileNotFoundError(f"pores/sample_{n}: photo or mask missing")
    if scale != 1.0:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
        truth = cv2.resize(truth, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST)
    if alter is not None:
        img, truth = alter(img, truth)
    ppm = PORES_PX_PER_MM * scale
    h, w = img.shape[:2]
    cam, pose, z = photo_camera(w, h, ppm)
    loops = region_loops(frame_region((w, h)), (w, h), ppm)
    lines = photo_lines(img, np.full((h, w), 255, np.uint8), ppm)      # as `clp detect --region frame` reads them
    det = detect(img, loops, z, cam, pose, settings, keep_arrays=True, register=False,   # a region has no outline to fit
                 lines=None if lines is None else lines.strokes)
    if not det.judged:
        return {"judged": False, "quality": det.quality, "truth": int(cv2.connectedComponents((truth > 0).astype(np.uint8))[0] - 1)}
    r = score_masks(full_labels(det, img.shape), len(det.defects) + len(det.gaps), truth,
                    centroids=[d.centroid_px for d in det.defects + det.gaps])
    r.update(judged=True, detections=len(det.defects) + len(det.gaps), gaps=len(det.gaps), ms=round(det.elapsed_ms, 1))
    u = det.underextrusion
    r.update(groove_depth=None if u is None else round(u.depth, 3), grooved=bool(u is not None and u.flagged),
             line_pitch_mm=None if lines is None else round(lines.pitch_mm, 3))
    return r


def fig1A_inputs(root: Path):
    """(image, outline loops in mm, ignore mask of the drawn marks, truth mask of the two boxes' insides)."""
    from ..vision.photo import region_loops

    d = root / "paper"
    img = cv2.imread(str(d / "fig1A_left_error_corners.png"), cv2.IMREAD_COLOR)
    marks = cv2.imread(str(d / "fig1A_left_drawn_marks.png"), cv2.IMREAD_GRAYSCALE)
    with open(d / "fig1A_left_outline.json", encoding="utf-8") as fh:
        outline = json.load(fh)
    h, w = img.shape[:2]
    ppm = float(outline.get("px_per_mm", FIG1A_PX_PER_MM))
    polys = [np.asarray(p, float) for p in outline["outer"]] + [np.asarray(p, float) for p in outline["holes"]]
    loops = region_loops(polys, (w, h), ppm)
    ink = (marks > 127).astype(np.uint8) * 255
    ignore = cv2.dilate(ink, np.ones((5, 5), np.uint8))        # the marks' anti-aliased fringe too
    # The boxes' insides: regions enclosed by the drawn marks (not touching the border), box-sized.
    n, lab, st, _ = cv2.connectedComponentsWithStats(cv2.bitwise_not(cv2.dilate(ink, np.ones((3, 3), np.uint8))), connectivity=4)
    truth = np.zeros((h, w), np.uint8)
    for i in range(1, n):
        x, y, bw, bh, a = st[i]
        if x > 0 and y > 0 and x + bw < w and y + bh < h and 100 < a < 0.05 * w * h:
            truth[lab == i] = 255
    return img, loops, ignore, truth, ppm


def transform_loops(loops, dx: float = 0.0, dy: float = 0.0, deg: float = 0.0, scale: float = 1.0):
    """Loops moved by (dx, dy) mm and turned by `deg` / scaled about their centroid (pose error)."""
    from ..gcode.model import Loop

    allp = np.concatenate([lp.points for lp in loops])
    c = (allp.min(axis=0) + allp.max(axis=0)) / 2
    a = math.radians(deg)
    R = scale * np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return [Loop((lp.points - c) @ R.T + c + (dx, dy), lp.object) for lp in loops]


def fig1A_case(root: Path, settings=None, dx=0.0, dy=0.0, deg=0.0, register=False) -> dict:
    from ..vision.detect import detect
    from ..vision.photo import photo_camera

    img, loops, ignore, truth, ppm = fig1A_inputs(root)
    h, w = img.shape[:2]
    cam, pose, z = photo_camera(w, h, ppm)
    if dx or dy or deg:
        loops = transform_loops(loops, dx, dy, deg)
    kw = {"register": False}
    if register:
        from ..vision.register import RegisterSettings

        kw["register"] = RegisterSettings(edge_mm=0.0)   # the outline was traced on the edges
    det = detect(img, loops, z, cam, pose, settings, keep_arrays=True, ignore=ignore, **kw)
    if not det.judged:
        return {"judged": False, "quality": det.quality, "truth": 2}
    r = score_masks(full_labels(det, img.shape), len(det.defects) + len(det.gaps), truth,
                    centroids=[d.centroid_px for d in det.defects + det.gaps])
    r.update(judged=True, detections=len(det.defects) + len(det.gaps), gaps=len(det.gaps))
    reg = getattr(det, "registration", None)
    if reg is not None:
        r["registration"] = reg
    return r


# ---- our renderer with injected pose error ---------------------------------
def pose_error(layers: int = 12, seed: int = 7, shift_mm: float = 0.5, turn_deg: float = 1.0) -> dict:
    """Rendered bellows layers (random colour, light, 0-5 defects) judged with the outline moved
    by `shift_mm` in a random direction and turned by +-`turn_deg` (a pose error), without and
    with registration; the registration's residual is the mean distance (mm) between the
    registered and the true outline points."""
    from ..gcode.moves import layer_moves
    from ..vision.camera import CameraModel
    from ..vision.detect import detect
    from ..vision.pose import capture_pose
    from ..vision.register import register, registered_loops
    from ..vision.render import COLOURS, Light, render_layer
    from .vision import Tally, bellows_file, sparse_moves

    pf = bellows_file(0.2)
    cam = CameraModel.example()
    rng = np.random.default_rng(seed)
    solid = [L.index for L in pf.layers[1:] if not sparse_moves(layer_moves(pf, L))]
    plain, regd = Tally(), Tally()
    resid, reg_ms, poor, blind = [], [], 0, []
    colours = list(COLOURS)
    for n in range(layers):
        idx = int(solid[int(rng.integers(len(solid)))])
        lay = pf.layer(idx)
        pose = capture_pose(lay.bbox, lay.z, cam)
        img, truth = render_layer(cam, pose, lay.z, layer_moves(pf, lay), below=layer_moves(pf, pf.layer(idx - 1)),
                                  height=lay.height, defects=int(rng.integers(0, 6)), colour=colours[n % len(colours)],
                                  light=Light.random(rng), seed=seed + n)
        a = rng.uniform(0, 2 * math.pi)
        off = transform_loops(lay.loops, shift_mm * math.cos(a), shift_mm * math.sin(a), turn_deg * (1 if n % 2 else -1))
        plain.add(detect(img, off, lay.z, cam, pose, register=False), truth["defects"], truth["voids"])
        det = detect(img, off, lay.z, cam, pose, register=True)
        regd.add(det, truth["defects"], truth["voids"])
        reg = register(img, off, lay.z, cam, pose)
        reg_ms.append(reg.elapsed_ms)
        blind.append(reg.blind_mm)
        if not reg.ok:
            poor += 1
            continue
        back = registered_loops(off, lay.z, cam, pose, reg)
        d = np.concatenate([np.hypot(*(b.points - t.points).T) for b, t in zip(back, lay.loops)])
        resid.append(float(d.mean()))
    return {"pose_error_layers": layers, "pose_error_mm": shift_mm, "pose_error_deg": turn_deg,
            "pose_error_recall_unregistered": round(plain.recall, 3), "pose_error_precision_unregistered": round(plain.precision, 3),
            "pose_error_recall_registered": round(regd.recall, 3), "pose_error_precision_registered": round(regd.precision, 3),
            "registration_residual_mm_median": round(float(np.median(resid)), 3) if resid else None,
            "registration_residual_mm_max": round(float(np.max(resid)), 3) if resid else None,
            "registration_poor_fits": poor, "registration_ms_median": round(float(np.median(reg_ms)), 1),
            "registration_blind_mm_max": round(float(np.max(blind)), 2) if blind else None}


def wrong_pose(layers: int = 24, seed: int = 77) -> dict:
    """Rendered bellows layers judged with the outline 2.5-6 mm off and turned up to 6 degrees:
    beyond the registration's search (1.5 mm, 3 degrees), a slipped camera mount. None may be
    judged: the bellows' walls repeat, so a search that cannot reach the right pose can lock onto
    a neighbouring wall with a sharp peak, and misregistration must never become a count."""
    from ..gcode.moves import layer_moves
    from ..vision.camera import CameraModel
    from ..vision.detect import detect
    from ..vision.pose import capture_pose
    from ..vision.render import Light, render_layer
    from .vision import bellows_file

    pf = bellows_file(0.2)
    cam = CameraModel.example()
    rng = np.random.default_rng(seed)
    cols = ("white", "red", "black", "natural", "grey", "green")
    judged = counted = 0
    fits, blinds = [], []
    for t in range(layers):
        idx = int(rng.integers(2, len(pf.layers) - 1))
        lay = pf.layer(idx)
        pose = capture_pose(lay.bbox, lay.z, cam)
        img, _ = render_layer(cam, pose, lay.z, layer_moves(pf, lay), below=layer_moves(pf, pf.layer(idx - 1)),
                              height=lay.height, colour=cols[t % len(cols)], light=Light.random(rng),
                              defects=int(rng.integers(0, 4)), seed=t)
        a, r = rng.uniform(0, 2 * math.pi), rng.uniform(2.5, 6.0)
        far = transform_loops(lay.loops, r * math.cos(a), r * math.sin(a), float(rng.uniform(-6, 6)))
        det = detect(img, far, lay.z, cam, pose)
        judged += int(det.judged)
        counted += int(bool(det.count))
        if det.registration:
            fits.append(det.registration["fit"])
            blinds.append(det.registration.get("blind_mm", 0.0))
    return {"wrong_pose_layers": layers, "wrong_pose_judged": judged, "wrong_pose_counted": counted,
            "wrong_pose_fit_max": round(max(fits), 2) if fits else None,
            "wrong_pose_blind_mm_min": round(min(blinds), 2) if blinds else None}


# ---- a clean real first layer against its own G-code ---------------------------------------
_FIRST_LAYER: dict = {}


def first_layer_inputs(root: Path, layer: int | None = None) -> dict:
    """The phone photo of a clean first layer and its G-code's first layer, the loops placed on
    the photo by the coarse silhouette fit (scale and pose unknown; ~4-7 s, so kept per process)."""
    from ..gcode.index import index_file
    from ..gcode.model import Loop
    from ..vision.photo import photo_camera, px_to_mm
    from ..vision.register import coarse_fit
    from ..vision.segment import outer_loops

    key = (str(root), layer)
    if key not in _FIRST_LAYER:
        d = root / "first-layer"
        img = cv2.imread(str(d / "first_layer_1920x1080.png"), cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"{d / 'first_layer_1920x1080.png'}: missing or unreadable")
        pf = index_file(str(d / "android_original.gcode"))
        lay = pf.layer(layer) if layer else next(L for L in pf.layers if L.loops)
        loops = outer_loops(lay.loops)
        pl = coarse_fit(img, loops)
        h, w = img.shape[:2]
        cam, pose, z = photo_camera(w, h, pl.px_per_mm)
        placed = [Loop(px_to_mm(pl.to_px(lp.points), (w, h), pl.px_per_mm), lp.object, lp.source) for lp in loops]
        _FIRST_LAYER[key] = {"img": img, "layer": lay.index, "placement": pl, "loops": placed, "cam": cam,
                             "pose": pose, "z": z}
    return _FIRST_LAYER[key]


def first_layer_case(root: Path, settings=None, layer: int | None = None, alter=None) -> dict:
    """The phone photo of a clean first layer: its G-code's first layer with loops placed on the
    photo by the coarse silhouette fit (scale and pose unknown), then registered and judged.
    Every detection is a false alarm. `alter(img) -> img`: the photo changed first (VARIANTS)."""
    from ..vision.detect import detect

    fl = first_layer_inputs(root, layer)
    det = detect(fl["img"] if alter is None else alter(fl["img"]), fl["loops"], fl["z"], fl["cam"], fl["pose"], settings, register=True)
    out = {"layer": fl["layer"], "placement": fl["placement"].to_dict(), "judged": det.judged, "quality": det.quality,
           "false_alarms": det.count, "gaps": len(det.gaps), "registration": det.registration}
    return out


def paint_bed_gaps(fl: dict, width_px: int, n: int = 4, length_mm: float = 3.0, seed: int = 1):
    """The clean first-layer photo with `n` straight gaps painted inside the part in the colour
    of the bed beside it (read 1.5-3 mm outside the outline): what a first layer's gap that
    shows the bed looks like where the bed is about as bright as the filament. Our own painting
    on a real photo, not a real gap. Returns (image, truth mask: 255 on each gap)."""
    from ..vision.segment import segment

    img0 = fl["img"]
    ppm = fl["placement"].px_per_mm
    seg = segment(fl["loops"], fl["z"], fl["cam"], fl["pose"], margin_mm=1.0)
    x0, y0, x1, y1 = seg.roi
    full = np.zeros(img0.shape[:2], np.uint8)
    full[y0:y1, x0:x1] = seg.layer_mask

    def k(mm: float) -> np.ndarray:                        # a disc of radius `mm`
        return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (int(2 * mm * ppm) | 1,) * 2)

    band = (cv2.dilate(full, k(3.0)) > 0) & ~(cv2.dilate(full, k(1.5)) > 0)
    bed = np.median(img0[band].reshape(-1, 3), axis=0)
    ys, xs = np.nonzero(seg.mask)
    rng = np.random.default_rng(seed)
    img, truth = img0.copy(), np.zeros(img0.shape[:2], np.uint8)
    length = int(round(length_mm * ppm))
    for _ in range(2000):
        if int(cv2.connectedComponents(truth)[0]) - 1 >= n:
            break
        i = int(rng.integers(len(ys)))
        cx, cy = int(xs[i]), int(ys[i])
        a = rng.uniform(0, math.pi)
        ex, ey = int(round(cx + length * math.cos(a))), int(round(cy + length * math.sin(a)))
        line = np.zeros_like(seg.mask)
        cv2.line(line, (cx, cy), (ex, ey), 255, width_px)
        on = line > 0
        far = cv2.dilate(truth[y0:y1, x0:x1], k(1.5)) > 0        # apart from the gaps painted before
        if not on.any() or (seg.mask[on] == 0).any() or far[on].any():
            continue
        sub = img[y0:y1, x0:x1]
        sub[on] = bed
        truth[y0:y1, x0:x1][on] = 255
    return img, truth


def first_layer_painted_case(root: Path, width_px: int, settings=None, n: int = 4, alter=None) -> dict:
    """Gaps of the bed's colour painted into the clean real first layer (`paint_bed_gaps`):
    found and false alarms, scored as the pores are. `alter(img) -> img`: the painted photo
    changed first (VARIANTS)."""
    from ..vision.detect import detect

    fl = first_layer_inputs(root)
    img, truth = paint_bed_gaps(fl, width_px, n=n)
    if alter is not None:
        img = alter(img)
    det = detect(img, fl["loops"], fl["z"], fl["cam"], fl["pose"], settings, register=True, keep_arrays=True)
    if not det.judged:
        return {"judged": False, "quality": det.quality}
    r = score_masks(full_labels(det, img.shape), len(det.defects) + len(det.gaps), truth,
                    centroids=[d.centroid_px for d in det.defects + det.gaps])
    r.update(judged=True, gaps=len(det.gaps))
    return r


# ---- the same photos as another camera or pipeline would hand them over ------------------
def _gamma(g: float):
    lut = np.clip(((np.arange(256) / 255.0) ** g) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return lambda img: cv2.LUT(img, lut)


def _jpeg(q: int):
    return lambda img: cv2.imdecode(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])[1], cv2.IMREAD_COLOR)


# What a held-back photo of the same kind may differ by: compression (JPEG's 8x8 blocks and
# half-resolution colour), a little defocus, another tone curve, another white balance. Not
# photos of other prints: the same content, so every change of a figure is the detector's.
VARIANTS = {
    "jpeg85": _jpeg(85),
    "jpeg60": _jpeg(60),
    "blur1": lambda img: cv2.GaussianBlur(img, (0, 0), 1.0),
    "gamma0.8": _gamma(0.8),
    "gamma1.25": _gamma(1.25),
    "warm": lambda img: np.clip(img * np.array([0.85, 1.0, 1.12]), 0, 255).astype(np.uint8),
}


def variant_figures(root: Path, settings=None) -> dict:
    """The pores, the clean first layer and its painted gaps (3 px) again through each of
    VARIANTS, and the pores turned by 90/180/270 degrees and mirrored (the detector has no
    preferred direction: the same pores should come out)."""
    def pores(alter):
        rs = [pores_case(root, n, settings=settings, alter=alter) for n in PORES]
        return sum(r.get("found", 0) for r in rs), sum(r.get("false_alarms", 0) for r in rs)

    def turn(k: int, flip: bool):
        def alter(img, truth):
            img, truth = np.rot90(img, k), np.rot90(truth, k)
            if flip:
                img, truth = img[:, ::-1], truth[:, ::-1]
            return np.ascontiguousarray(img), np.ascontiguousarray(truth)
        return alter

    out: dict = {}
    turned = [pores(turn(k, f)) for k in range(4) for f in (False, True)]
    out.update(variants_pores_turned_found_min=min(t[0] for t in turned), variants_pores_turned_found_max=max(t[0] for t in turned),
               variants_pores_turned_false_alarms_max=max(t[1] for t in turned))
    for name, fn in VARIANTS.items():
        out[f"variants_pores_{name}_found"], out[f"variants_pores_{name}_false_alarms"] = pores(lambda img, tr, fn=fn: (fn(img), tr))
        r = first_layer_case(root, settings, alter=fn)
        out[f"variants_first_layer_{name}_false_alarms"] = r["false_alarms"] if r["judged"] else "not judged"
        r = first_layer_painted_case(root, 3, settings, alter=fn)
        ok = r["judged"]
        out[f"variants_painted_{name}_found"] = r["found"] if ok else "not judged"
        out[f"variants_painted_{name}_false_alarms"] = r["false_alarms"] if ok else "not judged"
    return out


def pores_figures(root: Path, settings=None) -> dict:
    out: dict = {}
    for ppm in (PORES_PX_PER_MM, 40.0, 60.0):
        tag = "" if ppm == PORES_PX_PER_MM else f"_at{int(ppm)}"
        tot = {"truth": 0, "found": 0, "false_alarms": 0}
        for n in PORES:
            r = pores_case(root, n, scale=ppm / PORES_PX_PER_MM, settings=settings)
            for k in tot:
                tot[k] += r.get(k, 0) or 0
            if not tag:
                out.update({f"pores_{n}_{k}": r[k] for k in ("truth", "found", "false_alarms", "gaps", "groove_depth",
                                                               "grooved", "line_pitch_mm") if k in r})
                if not r.get("judged"):
                    out[f"pores_{n}_quality"] = r.get("quality")
        out[f"pores_recall{tag}"] = round(tot["found"] / tot["truth"], 3) if tot["truth"] else None
        out[f"pores_precision{tag}"] = round(tot["found"] / (tot["found"] + tot["false_alarms"]), 3) \
            if tot["found"] + tot["false_alarms"] else None
        if not tag:
            out.update(pores_total=tot["truth"], pores_found=tot["found"], pores_false_alarms=tot["false_alarms"])
    return out


def fig1A_grooves(root: Path) -> dict:
    """The groove test on fig. 1A as `clp detect --region` runs it: the lines read off the photo
    inside its traced outline (no G-code). A well-printed layer: must not be flagged."""
    from ..vision.detect import detect
    from ..vision.grooves import photo_lines
    from ..vision.photo import photo_camera
    from ..vision.segment import segment

    img, loops, ignore, _, ppm = fig1A_inputs(root)
    h, w = img.shape[:2]
    cam, pose, z = photo_camera(w, h, ppm)
    seg = segment(loops, z, cam, pose)
    region = np.zeros((h, w), np.uint8)
    x0, y0, x1, y1 = seg.roi
    region[y0:y1, x0:x1] = seg.mask
    region[ignore > 0] = 0
    lines = photo_lines(img, region, ppm)
    if lines is None:
        return {"fig1A_line_pitch_mm": None, "fig1A_groove_depth": None, "fig1A_grooved": False}
    det = detect(img, loops, z, cam, pose, ignore=ignore, register=False, lines=lines.strokes)
    u = det.underextrusion
    return {"fig1A_line_pitch_mm": round(lines.pitch_mm, 3), "fig1A_groove_depth": None if u is None else round(u.depth, 3),
            "fig1A_grooved": bool(u is not None and u.flagged)}


def fig1A_figures(root: Path, settings=None) -> dict:
    from ..vision.detect import DetectSettings

    out: dict = {}
    r = fig1A_case(root, settings)
    out.update(fig1A_defects=r.get("truth"), fig1A_found=r.get("found"), fig1A_false_alarms=r.get("false_alarms"),
               fig1A_gaps=r.get("gaps"))
    f = fig1A_case(root, DetectSettings(mode="fixed"))
    out.update(fig1A_fixed_found=f.get("found"), fig1A_fixed_false_alarms=f.get("false_alarms"))
    out.update(fig1A_grooves(root))
    offs = [(0.5 * math.cos(a), 0.5 * math.sin(a), 0.0) for a in np.arange(8) * math.pi / 4] + [(0, 0, 1.0), (0, 0, -1.0)]
    for reg in (False, True):
        found, fa, unjudged = [], [], 0
        for dx, dy, deg in offs:
            r = fig1A_case(root, settings, dx, dy, deg, register=reg)
            if not r.get("judged"):
                unjudged += 1
                continue
            found.append(r["found"])
            fa.append(r["false_alarms"])
        tag = "registered" if reg else "unregistered"
        out[f"fig1A_moved_{tag}_found_min"] = min(found) if found else None
        out[f"fig1A_moved_{tag}_false_alarms_max"] = max(fa) if fa else None
        out[f"fig1A_moved_{tag}_false_alarms_total"] = sum(fa)
        out[f"fig1A_moved_{tag}_unjudged"] = unjudged
    out["fig1A_moved_cases"] = len(offs)
    return out


def run(quick: bool = False) -> dict:
    root = photos_dir()
    if root is None:
        return {"error": "real photos not found: put shared/real-photos beside the clone or set CLP_REAL_PHOTOS"}
    out: dict = {"real_photos": str(root)}
    out.update(pores_figures(root))
    out.update(fig1A_figures(root))
    fl = first_layer_case(root)
    out.update(first_layer_layer=fl["layer"], first_layer_judged=fl["judged"], first_layer_false_alarms=fl["false_alarms"],
               first_layer_gaps=fl["gaps"],
               first_layer_px_per_mm=fl["placement"]["px_per_mm"], first_layer_fit_deg=fl["placement"]["deg"],
               first_layer_coarse_fit_ms=fl["placement"]["elapsed_ms"],
               first_layer_registration_fit=(fl["registration"] or {}).get("fit"))
    if not fl["judged"]:
        out["first_layer_quality"] = fl["quality"]
    for wpx in (2, 3, 4):
        r = first_layer_painted_case(root, wpx)
        out.update({f"first_layer_painted_{wpx}px_{k}": r.get(k) for k in ("truth", "found", "false_alarms")})
    out.update(variant_figures(root))
    out.update(pose_error(layers=6 if quick else 24))
    out.update(wrong_pose(layers=8 if quick else 24))
    for name, st in stats_table(root, renders=3 if quick else 6).items():
        out.update({f"stats_{name}_{k}": v for k, v in st.items()})
    return out


# ---- the renderer against reality: image statistics ---------------------------------------
def image_stats(img: np.ndarray, mask: np.ndarray, px_per_mm: float) -> dict:
    """Statistics of a layer's look, comparable across photos and scales: brightness spread
    relative to the median (histogram), saturated fraction, edge energy (median gradient at
    0.1 mm smoothing over the median), the share of spectral power at the line-pitch band
    (1.5-4 cycles/mm) and the dominant ridge pitch (mm) in that band."""
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
    m = mask > 0
    v = gray[m].astype(np.float32)
    med = float(np.median(v)) or 1.0
    p5, p25, p75, p95 = (float(x) for x in np.percentile(v, [5, 25, 75, 95]))
    g = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), max(0.5, 0.1 * px_per_mm / 2))
    mag = cv2.magnitude(cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)) / 8.0
    edge = float(np.median(mag[m])) * px_per_mm / med          # per mm, relative to the median
    # spectrum of the largest square inside the mask's bounding box, mean-filled outside the mask
    ys, xs = np.nonzero(m)
    y0, y1, x0, x1 = ys.min(), ys.max(), xs.min(), xs.max()
    n = int(min(y1 - y0, x1 - x0, 512))
    cy, cx = (y0 + y1) // 2, (x0 + x1) // 2
    sub = gray[cy - n // 2: cy - n // 2 + n, cx - n // 2: cx - n // 2 + n].astype(np.float32)
    sm = m[cy - n // 2: cy - n // 2 + n, cx - n // 2: cx - n // 2 + n]
    sub = np.where(sm, sub, med) - med
    win = np.outer(np.hanning(n), np.hanning(n))
    P = np.abs(np.fft.fftshift(np.fft.fft2(sub * win))) ** 2
    fy, fx = np.meshgrid(np.fft.fftshift(np.fft.fftfreq(n)), np.fft.fftshift(np.fft.fftfreq(n)), indexing="ij")
    f = np.hypot(fx, fy) * px_per_mm                          # cycles per mm
    band = (f >= 1.5) & (f <= 4.0)
    tot = P[(f > 0.2) & (f < 0.5 * px_per_mm)].sum()
    share = float(P[band].sum() / tot) if tot > 0 else 0.0
    pitch = float(1.0 / f[band][int(np.argmax(P[band]))]) if band.any() else None
    return {"spread_p5": round(p5 / med, 3), "spread_p95": round(p95 / med, 3), "iqr": round((p75 - p25) / med, 3),
            "saturated": round(float((v >= 250).mean()), 4), "edge_per_mm": round(edge, 3),
            "pitch_band_power": round(share, 3), "ridge_pitch_mm": None if pitch is None else round(pitch, 3)}


def stats_table(root: Path, renders: int = 4, seed: int = 5) -> dict:
    """image_stats of the real photos and of our renderer (plain light and `Light.real`)."""
    from ..gcode.moves import layer_moves
    from ..vision.camera import CameraModel
    from ..vision.pose import capture_pose
    from ..vision.render import Light, render_layer
    from ..vision.segment import segment
    from .vision import bellows_file

    out: dict = {}
    for n in PORES:
        img = cv2.imread(str(root / "pores" / f"sample_{n}_raw.jpg"))
        h, w = img.shape[:2]
        m = np.zeros((h, w), np.uint8)
        m[8:h - 8, 8:w - 8] = 255
        out[f"pores_{n}"] = image_stats(img, m, PORES_PX_PER_MM)
    img, loops, ignore, truth, ppm = fig1A_inputs(root)
    from ..vision.photo import photo_camera

    cam, pose, z = photo_camera(img.shape[1], img.shape[0], ppm)
    seg = segment(loops, z, cam, pose, margin_mm=0.3)
    mf = np.zeros(img.shape[:2], np.uint8)
    x0, y0, x1, y1 = seg.roi
    mf[y0:y1, x0:x1] = seg.mask
    mf[ignore > 0] = 0
    out["fig1A"] = image_stats(img, mf, ppm)
    pf = bellows_file(0.2)
    camx = CameraModel.example()
    rng = np.random.default_rng(seed)
    for tag, colour, light_of in (("render_plain", "white", lambda r: Light()), ("render_random", "grey", Light.random),
                                  ("render_real", "natural", Light.real)):
        rows = []
        for k in range(renders):
            idx = int(rng.choice([2, 3, 8, 120]))
            lay = pf.layer(idx)
            p = capture_pose(lay.bbox, lay.z, camx)
            im, _ = render_layer(camx, p, lay.z, layer_moves(pf, lay), below=layer_moves(pf, pf.layer(idx - 1)),
                                 height=lay.height, colour=colour, light=light_of(rng), seed=seed + k)
            sg = segment(lay.loops, lay.z, camx, p, margin_mm=0.3)
            mk = np.zeros(im.shape[:2], np.uint8)
            a0, b0, a1, b1 = sg.roi
            mk[b0:b1, a0:a1] = sg.mask
            rows.append(image_stats(im, mk, sg.px_per_mm))
        out[tag] = {key: (round(float(np.median([r[key] for r in rows if r[key] is not None])), 3)
                          if any(r[key] is not None for r in rows) else None) for key in rows[0]}
    return out
