"""Vision benchmarks: detection speed on a 4K bellows frame against the paper's pipeline,
and detection accuracy on rendered bellows layers with random defects, colours and light.

    detect_4k_ms               median, one core: registration + segmentation + detection of a decoded 3840x2160 frame
    detect_4k_unregistered_ms, registration_4k_ms   the same without registration, and registration alone
    reference_pipeline_4k_ms   the paper's public-code pipeline on the same frame: full-frame
                               cv2.undistort, full-frame masks, threshold, components
    detect_speedup             reference / ours
    detect_recall, detect_precision, locate_error_mm   auto mode (median error, mm), and
    fixed_* beside it, and auto_recall_<colour> / auto_precision_<colour> per colour
    gap_recall, gap_precision, gap_length_error_mm, gap_width_error_mm   thin gaps between lines (`seam`)
    underextrusion_<pct>_flagged, _mean_tally, _mean_holes, _mean_gaps, _layers   solid layers at 100, 80,
                               65, 50 % of their E: how many the default policy would correct;
                               _grooved, _mean_depth: the layer-level groove test (vision/grooves.py)
A detection (a hole, or a gap along the lines) matches a true defect when its centroid is within
max(1 mm, 0.6 x the defect's length); each true defect matches at most one detection.
"""
from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

NAME = "vision"


# ---- matching -------------------------------------------------------------
def match(detected: Sequence, truth: Sequence[dict]) -> tuple[int, int, int, list[float]]:
    """(true positives, false positives, false negatives, location errors mm) for one frame.
    Greedy on distance: the closest admissible pairs first."""
    pairs = []
    for i, d in enumerate(detected):
        for j, t in enumerate(truth):
            dist = math.hypot(d.x_mm - t["x_mm"], d.y_mm - t["y_mm"])
            if dist <= max(1.0, 0.6 * t["size_mm"]):
                pairs.append((dist, i, j))
    pairs.sort()
    used_d, used_t, errs = set(), set(), []
    for dist, i, j in pairs:
        if i in used_d or j in used_t:
            continue
        used_d.add(i)
        used_t.add(j)
        errs.append(dist)
    tp = len(errs)
    return tp, len(detected) - tp, len(truth) - tp, errs


@dataclass
class Tally:
    tp: int = 0
    fp: int = 0
    fn: int = 0
    errors: list[float] = field(default_factory=list)
    unjudged: int = 0
    frames: int = 0

    voids: int = 0

    def add(self, det, truth: Sequence[dict], voids: Sequence[dict] = ()) -> None:
        """One frame: a detection on one of the toolpath's own voids (and on no injected
        defect) is a real slicer-made hole, counted apart, not a false positive."""
        self.frames += 1
        if not det.judged:
            self.unjudged += 1
            self.fn += len(truth)      # a frame it cannot judge finds nothing
            return
        found = list(det.defects) + list(getattr(det, "gaps", []) or [])   # holes and gaps along the lines
        tp, fp, fn, errs = match(found, truth)
        if fp and voids:
            matched = _matched(found, truth)
            rest, hits = split_voids([d for i, d in enumerate(found) if i not in matched], voids)
            self.voids += hits
            fp = len(rest)
        self.tp += tp
        self.fp += fp
        self.fn += fn
        self.errors += errs

    @property
    def recall(self) -> float:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else 1.0

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else 1.0

    @property
    def median_error(self) -> float:
        return float(statistics.median(self.errors)) if self.errors else float("nan")


def _matched(detected: Sequence, truth: Sequence[dict]) -> set[int]:
    """The indices of the detections that match a true defect."""
    return match_pairs(detected, truth)[0]


def match_pairs(detected: Sequence, truth: Sequence[dict]) -> tuple[set[int], set[int]]:
    """Detections paired with true defects, nearest first, each at most once, within
    max(1 mm, 0.6 x its size): (the detections' indices, the true defects' indices)."""
    pairs = sorted((math.hypot(d.x_mm - t["x_mm"], d.y_mm - t["y_mm"]), i, j) for i, d in enumerate(detected)
                   for j, t in enumerate(truth) if math.hypot(d.x_mm - t["x_mm"], d.y_mm - t["y_mm"]) <= max(1.0, 0.6 * t["size_mm"]))
    used_d, used_t = set(), set()
    for _, i, j in pairs:
        if i not in used_d and j not in used_t:
            used_d.add(i)
            used_t.add(j)
    return used_d, used_t


def split_voids(detected: Sequence, voids: Sequence[dict], radius_mm: float = 0.6) -> tuple[list, int]:
    """Detections not on one of the toolpath's own voids (the renderer's truth["voids"]), and
    how many were on one: a slicer-made hole is real, so it is no false positive either."""
    rest, hits = [], 0
    for d in detected:
        if any(math.hypot(d.x_mm - v["x_mm"], d.y_mm - v["y_mm"]) <= max(radius_mm, v["size_mm"]) for v in voids):
            hits += 1
        else:
            rest.append(d)
    return rest, hits


# ---- the paper's pipeline (its public code's steps), for the speed comparison --------------
def reference_pipeline(image: np.ndarray, loops, z: float, camera, pose, threshold: float = 90.0,
                       min_area: float = 15, max_area: float = 300) -> int:
    """Full-frame undistort, one full-frame mask per contour XORed, grayscale, blur, binary
    threshold, mask, connected components, area filter: the defect count."""
    K, dist = camera.camera_matrix, camera.dist_coeffs
    und = cv2.undistort(image, K, dist)
    gray = cv2.cvtColor(und, cv2.COLOR_BGR2GRAY)
    mask = np.zeros(gray.shape, np.uint8)
    T = camera.T_camera_bed(pose)
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    for lp in loops:
        pts3 = np.column_stack([lp.points, np.full(len(lp.points), z)]).astype(np.float64)
        px, _ = cv2.projectPoints(pts3, rvec, T[:3, 3], K, np.zeros(5))
        m = np.zeros(gray.shape, np.uint8)
        cv2.fillPoly(m, [np.round(px).astype(np.int32).reshape(-1, 1, 2)], 255)
        mask = cv2.bitwise_xor(mask, m)
    blur = cv2.GaussianBlur(gray, (5, 5), 0)
    _, th = cv2.threshold(blur, threshold, 255, cv2.THRESH_BINARY_INV)
    seg = cv2.bitwise_and(th, mask)
    n, _, stats, _ = cv2.connectedComponentsWithStats(seg, connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    return int(np.count_nonzero((areas >= min_area) & (areas <= max_area)))


def _times_ms(fn, reps: int) -> list[float]:
    fn()                                  # warm up (first-call allocations)
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    return ts


# ---- the benchmark -------------------------------------------------------------------------
def bellows_file(height: float = 0.2):
    import gzip
    import os

    from ..gcode.index import index_bytes

    src = os.path.join(os.path.dirname(__file__), "..", "data", f"bellow_{height}.gcode.gz")
    with gzip.open(src, "rb") as fh:
        data = fh.read()
    return index_bytes(data, f"bellow_{height}.gcode")


def speed(pf, reps: int) -> dict:
    from ..gcode.moves import layer_moves
    from ..vision.camera import CameraModel
    from ..vision.detect import detect
    from ..vision.pose import capture_pose
    from ..vision.render import render_layer

    cam = CameraModel.example()
    lay = max(pf.layers[1:], key=lambda L: (len(L.loops), sum(len(lp.points) for lp in L.loops)))
    pose = capture_pose(lay.bbox, lay.z, cam)
    img, _ = render_layer(cam, pose, lay.z, layer_moves(pf, lay), below=layer_moves(pf, pf.layer(lay.index - 1)),
                          height=lay.height, defects=3, seed=11)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    from ..vision.register import register

    try:
        t_ours = _times_ms(lambda: detect(img, lay.loops, lay.z, cam, pose), reps)
        t_noreg = _times_ms(lambda: detect(img, lay.loops, lay.z, cam, pose, register=False), reps)
        t_reg = _times_ms(lambda: register(img, lay.loops, lay.z, cam, pose), reps)
        t_ref = _times_ms(lambda: reference_pipeline(img, lay.loops, lay.z, cam, pose), max(3, reps // 3))
    finally:
        cv2.setNumThreads(threads)
    ours, ref = statistics.median(t_ours), statistics.median(t_ref)
    det = detect(img, lay.loops, lay.z, cam, pose)
    # The minimum is what the code costs on an idle core; the median includes other load.
    return {"detect_4k_ms": round(ours, 2), "reference_pipeline_4k_ms": round(ref, 2),
            "detect_speedup": round(ref / ours, 1) if ours > 0 else None,
            "detect_4k_ms_min": round(min(t_ours), 2), "reference_pipeline_4k_ms_min": round(min(t_ref), 2),
            "detect_4k_unregistered_ms": round(statistics.median(t_noreg), 2),
            "detect_4k_unregistered_ms_min": round(min(t_noreg), 2),
            "registration_4k_ms": round(statistics.median(t_reg), 2), "registration_4k_ms_min": round(min(t_reg), 2),
            "load_average_1min": round(__import__("os").getloadavg()[0], 2),
            "speed_layer": lay.index, "speed_roi_px": (det.roi[2] - det.roi[0]) * (det.roi[3] - det.roi[1])}


def accuracy(pf, layers: int, seed: int = 2024) -> dict:
    from ..gcode.moves import layer_moves
    from ..vision.camera import CameraModel
    from ..vision.detect import DetectSettings, detect
    from ..vision.pose import capture_pose
    from ..vision.render import COLOURS, Light, render_layer

    rng = np.random.default_rng(seed)
    plain = CameraModel.example()
    lens = CameraModel(plain.image_size, plain.camera_matrix, np.array([-0.08, 0.02, 0.0005, -0.0005, 0.0]),
                       plain.T_camera_nozzle)
    colours = list(COLOURS)
    modes = {"auto": DetectSettings(), "fixed": DetectSettings(mode="fixed"), "paper": DetectSettings.preset("paper")}
    tallies = {m: {"ALL": Tally()} for m in modes}
    clean_frames = clean_flagged = injected = 0
    cache: dict[int, object] = {}

    def moves(i):
        if i not in cache:
            cache[i] = layer_moves(pf, pf.layer(i))
        return cache[i]

    solid = [L.index for L in pf.layers[1:] if not sparse_moves(moves(L.index))]
    for n in range(layers):
        idx = int(solid[int(rng.integers(len(solid)))])
        lay = pf.layer(idx)
        colour = colours[n % len(colours)]
        cam = lens if n % 4 == 3 else plain
        light = Light.random(rng)
        count = int(rng.integers(0, 6))
        pose = capture_pose(lay.bbox, lay.z, cam)
        img, truth = render_layer(cam, pose, lay.z, moves(idx), below=moves(idx - 1), height=lay.height,
                                  defects=count, colour=colour, light=light, seed=seed + n)
        injected += len(truth["defects"])
        for m, s in modes.items():
            det = detect(img, lay.loops, lay.z, cam, pose, s)
            before = tallies[m]["ALL"].fp
            for key in ("ALL", colour):
                tallies[m].setdefault(key, Tally()).add(det, truth["defects"], truth["voids"])
            if m == "auto" and not truth["defects"]:
                clean_frames += 1
                clean_flagged += int(tallies[m]["ALL"].fp > before or not det.judged)
    out: dict = {}
    a, f, p = tallies["auto"]["ALL"], tallies["fixed"]["ALL"], tallies["paper"]["ALL"]
    out.update(detect_recall=round(a.recall, 4), detect_precision=round(a.precision, 4),
               locate_error_mm=round(a.median_error, 3),
               fixed_recall=round(f.recall, 4), fixed_precision=round(f.precision, 4),
               fixed_locate_error_mm=round(f.median_error, 3),
               paper_preset_recall=round(p.recall, 4), paper_preset_precision=round(p.precision, 4),
               layers_rendered=layers, layers_skipped_sparse=len(pf.layers) - 1 - len(solid), defects_injected=injected, clean_layers=clean_frames,
               clean_layers_with_false_alarm=clean_flagged, unjudged_frames=a.unjudged,
               slicer_voids_detected=a.voids)
    for c in colours:
        for m in ("auto", "fixed"):
            t = tallies[m].get(c)
            if t is not None:
                out[f"{m}_recall_{c}"] = round(t.recall, 3)
                out[f"{m}_precision_{c}"] = round(t.precision, 3)
    return out


def sparse_moves(mv) -> bool:
    """Layers with sparse or bridge infill are not solid inside their outline: the gaps between
    the infill lines are open by design and read dark (docs/vision.md); the benchmark leaves them out."""
    feats = set(f for f, k in zip(mv.feature, mv.kind) if k == 2)
    return bool(feats & {"internal infill", "bridge infill", "sparse infill"})


def run(quick: bool = False) -> dict:
    pf = bellows_file(0.2)
    out = speed(pf, reps=10 if quick else 40)
    out.update(accuracy(pf, layers=27 if quick else 216))
    out.update(gaps(pf, layers=9 if quick else 45))
    out.update(heldout(pf, layers=9 if quick else 54))
    out.update(underextrusion(pf))
    return out


UNDER_LEVELS = (1.0, 0.8, 0.65, 0.5)


def underextrusion(pf, layers: int = 6, seed: int = 1313) -> dict:
    """Solid bellows layers with every move's E scaled to 100, 80, 65, 50 %, no defect injected:
    the lines narrow (Strokes.widths) and the layer below shows, shadowed, in the grooves
    between them. The same `layers` layers, colours and light at every level. A layer is
    flagged when the detector's tally (holes + the gaps' weight, Detection.count) reaches the
    default policy's threshold (control/policy.py, count >= threshold corrects). Detection is
    given the layer's lines (coverage: the G-code's moves at their E, not the scaled ones), as
    the controller gives them by default (Policy.coverage): the layer-level groove test
    (vision/grooves.py) needs them. `_grooved`: layers whose grooves alone were found
    (Detection.underextrusion flagged); `_mean_depth`: their groove depth (1 - groove / line top)."""
    from ..control.policy import Policy
    from ..control.steps import coverage_moves
    from ..gcode.moves import layer_moves
    from ..vision.camera import CameraModel
    from ..vision.detect import detect
    from ..vision.pose import capture_pose
    from ..vision.render import Light, Strokes, render_layer

    rng = np.random.default_rng(seed)
    cam = CameraModel.example()
    thr = Policy().threshold
    colours = ("white", "grey", "red", "black", "natural", "green")
    solid = [L.index for L in pf.layers[1:] if not sparse_moves(layer_moves(pf, L))]
    picks = []
    for n in range(layers):
        idx = int(solid[int(rng.integers(len(solid)))])
        lay = pf.layer(idx)
        picks.append((lay, Strokes.of(layer_moves(pf, lay)), layer_moves(pf, pf.layer(idx - 1)),
                      colours[n % len(colours)], Light.random(rng)))
    cover = [coverage_moves(pf, lay) for lay, *_ in picks]
    out: dict = {"underextrusion_threshold": thr}
    for f in UNDER_LEVELS:
        tallies, holes, gaps_n, flagged, unjudged, grooved, depths = [], [], [], 0, 0, 0, []
        for n, (lay, full, below, colour, light) in enumerate(picks):
            st = Strokes(full.x0, full.y0, full.x1, full.y1, full.e * f)
            pose = capture_pose(lay.bbox, lay.z, cam)
            img, _ = render_layer(cam, pose, lay.z, st, below=below, height=lay.height,
                                  colour=colour, light=light, seed=seed + n, grooves=True)
            det = detect(img, lay.loops, lay.z, cam, pose, coverage=cover[n], layer_height=lay.height)
            if not det.judged:
                unjudged += 1
                continue
            u = det.underextrusion
            if u is not None:
                depths.append(u.depth)
                grooved += int(u.flagged)
            tallies.append(det.count)
            holes.append(len(det.defects))
            gaps_n.append(len(det.gaps))
            flagged += int(det.count >= thr)
        k = f"underextrusion_{int(round(f * 100))}"
        out[f"{k}_layers"] = layers
        out[f"{k}_flagged"] = flagged
        out[f"{k}_unjudged"] = unjudged
        out[f"{k}_mean_tally"] = round(float(np.mean(tallies)), 2) if tallies else None
        out[f"{k}_mean_holes"] = round(float(np.mean(holes)), 2) if holes else None
        out[f"{k}_mean_gaps"] = round(float(np.mean(gaps_n)), 2) if gaps_n else None
        out[f"{k}_grooved"] = grooved
        out[f"{k}_mean_depth"] = round(float(np.mean(depths)), 3) if depths else None
    out.update(underextrusion_photo())
    return out


def raster_photo(f: float, colour: str, seed: int = 3) -> tuple[np.ndarray, float]:
    """A 24 x 20 mm block of 45-degree raster infill over a -45-degree layer, every move's E x `f`,
    rendered with the groove shading by the head camera; its inner 18 x 14 mm cut out as a photo
    without G-code. Returns (BGR photo, px per mm)."""
    from ..vision.camera import CameraModel
    from ..vision.pose import capture_pose
    from ..vision.render import Light, Strokes, rect_loop, render_layer, synthetic_layer
    from ..vision.segment import project_loops

    cam = CameraModel.example()
    _, st = synthetic_layer([((-12, -10, 12, 10), [], None)], infill_deg=45.0)
    _, below = synthetic_layer([((-12, -10, 12, 10), [], None)], infill_deg=-45.0)
    z = 2.0
    pose = capture_pose((-12, -10, 12, 10), z, cam)
    img, _ = render_layer(cam, pose, z, Strokes(st.x0, st.y0, st.x1, st.y1, st.e * f), below=below,
                          colour=colour, light=Light(), seed=seed, grooves=True)
    c = project_loops([rect_loop(-9, -7, 9, 7)], z, cam, pose)[0]
    (x0, y0), (x1, y1) = np.floor(c.min(axis=0)).astype(int), np.ceil(c.max(axis=0)).astype(int)
    ph = np.ascontiguousarray(img[y0:y1, x0:x1])
    return ph, ph.shape[1] / 18.0


def underextrusion_photo(colours=("white", "red", "black", "natural", "grey"), seed: int = 3) -> dict:
    """The same levels judged as a photo without G-code (`clp detect --px-per-mm S --region frame`)
    of `raster_photo`, the lines read off the photo's own spectrum (vision/grooves.photo_lines).
    `underextrusion_photo_<pct>_grooved` of the colours."""
    from ..vision.detect import detect
    from ..vision.grooves import photo_lines
    from ..vision.photo import frame_region, photo_camera, region_loops

    out: dict = {"underextrusion_photo_layers": len(colours)}
    for f in UNDER_LEVELS:
        grooved, read, depths = 0, 0, []
        for colour in colours:
            ph, ppm = raster_photo(f, colour, seed)
            h, w = ph.shape[:2]
            lines = photo_lines(ph, np.full((h, w), 255, np.uint8), ppm)
            if lines is None:
                continue
            read += 1
            pc, pp, pz = photo_camera(w, h, ppm)
            det = detect(ph, region_loops(frame_region((w, h)), (w, h), ppm), pz, pc, pp, register=False, lines=lines.strokes)
            if det.underextrusion is not None:
                depths.append(det.underextrusion.depth)
                grooved += int(det.underextrusion.flagged)
        k = f"underextrusion_photo_{int(round(f * 100))}"
        out[f"{k}_lines_read"] = read
        out[f"{k}_grooved"] = grooved
        out[f"{k}_mean_depth"] = round(float(np.mean(depths)), 3) if depths else None
    return out


def gaps(pf, layers: int, seed: int = 77) -> dict:
    """Thin gaps between lines (the renderer's `seam`: two neighbouring infill lines apart by
    0.1-0.25 mm over 1.5-6 mm) on solid bellows layers, random colour and light. A seam is found
    when a gap (or, for the wider ones, a hole) lies within max(1 mm, 0.6 x its length) of its
    centre; other gaps are false. Length and width errors of the gaps that matched."""
    from ..gcode.moves import layer_moves
    from ..vision.camera import CameraModel
    from ..vision.detect import detect
    from ..vision.pose import capture_pose
    from ..vision.render import COLOURS, DefectSpec, Light, render_layer

    rng = np.random.default_rng(seed)
    cam = CameraModel.example()
    colours = list(COLOURS)
    solid = [L.index for L in pf.layers[1:] if not sparse_moves(layer_moves(pf, L))]
    seams = found = as_gap = false_gaps = 0
    len_err, wid_err = [], []
    for n in range(layers):
        idx = int(solid[int(rng.integers(len(solid)))])
        lay = pf.layer(idx)
        mv = layer_moves(pf, lay)
        feats = np.array([f for f, k in zip(mv.feature, mv.kind)]) if len(mv.x0) else np.zeros(0)
        L = np.hypot(mv.x1 - mv.x0, mv.y1 - mv.y0)
        ok = (mv.e > 0) & (L > 4.0) & np.array(["infill" in str(f) for f in feats], bool)
        idxs = np.nonzero(ok)[0]
        specs = []
        for _ in range(int(rng.integers(1, 4)) if len(idxs) else 0):
            k = int(idxs[int(rng.integers(len(idxs)))])
            length = float(min(rng.uniform(1.5, 6.0), L[k] - 1.0))
            width = float(rng.uniform(0.1, 0.25))
            t = rng.uniform(0.3, 0.7)
            cx, cy = mv.x0[k] + t * (mv.x1[k] - mv.x0[k]), mv.y0[k] + t * (mv.y1[k] - mv.y0[k])
            ux, uy = (mv.x1[k] - mv.x0[k]) / L[k], (mv.y1[k] - mv.y0[k]) / L[k]
            side = 1 if rng.random() < 0.5 else -1
            cx, cy = cx - side * uy * 0.225, cy + side * ux * 0.225        # at the line's edge, between it and its neighbour
            if any(math.hypot(cx - s.x_mm, cy - s.y_mm) < 4.0 for s in specs):
                continue
            specs.append(DefectSpec(float(cx), float(cy), length, "seam", angle_deg=math.degrees(math.atan2(uy, ux)), width_mm=width))
        pose = capture_pose(lay.bbox, lay.z, cam)
        img, truth = render_layer(cam, pose, lay.z, mv, below=layer_moves(pf, pf.layer(idx - 1)), height=lay.height,
                                  defects=specs, colour=colours[n % len(colours)], light=Light.random(rng), seed=seed + n)
        det = detect(img, lay.loops, lay.z, cam, pose)
        if not det.judged:
            seams += len(specs)
            continue
        used = set()
        for sp in specs:
            seams += 1
            r = max(1.0, 0.6 * sp.size_mm)
            g = [(math.hypot(gp.x_mm - sp.x_mm, gp.y_mm - sp.y_mm), j) for j, gp in enumerate(det.gaps)
                 if j not in used and math.hypot(gp.x_mm - sp.x_mm, gp.y_mm - sp.y_mm) <= r]
            if g:
                j = min(g)[1]
                used.add(j)
                found += 1
                as_gap += 1
                len_err.append(abs(det.gaps[j].length_mm - sp.size_mm))
                wid_err.append(abs(det.gaps[j].width_mm - (sp.width_mm or 0.15)))
            elif any(math.hypot(d.x_mm - sp.x_mm, d.y_mm - sp.y_mm) <= r for d in det.defects):
                found += 1
        false_gaps += len(det.gaps) - len(used)
    return {"gap_seams": seams, "gap_recall": round(found / seams, 3) if seams else None,
            "gap_recall_as_gap": round(as_gap / seams, 3) if seams else None,
            "gap_false": false_gaps, "gap_precision": round(as_gap / (as_gap + false_gaps), 3) if as_gap + false_gaps else None,
            "gap_length_error_mm": round(float(np.median(len_err)), 3) if len_err else None,
            "gap_width_error_mm": round(float(np.median(wid_err)), 3) if wid_err else None}


def heldout_frames(pf, layers: int, seed: int = 4242, every: str | None = None, keep=None):
    """The held-out frames: (n, colour, image, truth, layer, camera, pose, light) per frame, every
    colour in turn (`every`: all in that colour; the same layers, pores and light). `keep(colour)`
    False: that frame is not rendered (its random draws are, so the others stay the same)."""
    from ..gcode.moves import layer_moves
    from ..vision.camera import CameraModel
    from ..vision.pose import capture_pose
    from ..vision.render import COLOURS, DefectSpec, Light, render_layer

    rng = np.random.default_rng(seed)
    cam = CameraModel.example()
    colours = list(COLOURS)
    solid = [L.index for L in pf.layers[1:] if not sparse_moves(layer_moves(pf, L))]
    for n in range(layers):
        idx = int(solid[int(rng.integers(len(solid)))])
        colour = every or colours[n % len(colours)]
        ndef = int(rng.integers(1, 5))
        if keep is not None and not keep(colour):
            Light.real(rng)
            continue
        lay = pf.layer(idx)
        mv, below = layer_moves(pf, lay), layer_moves(pf, pf.layer(idx - 1))
        pose = capture_pose(lay.bbox, lay.z, cam)
        _, t0 = render_layer(cam, pose, lay.z, mv, below=below, height=lay.height, defects=ndef,
                             defect_size=(0.4, 2.5), seed=seed + n, full_frame=False)
        specs = [DefectSpec(d["x_mm"], d["y_mm"], d["size_mm"], "pore") for d in t0["defects"]]
        light = Light.real(rng)
        img, truth = render_layer(cam, pose, lay.z, mv, below=below, height=lay.height, defects=specs, colour=colour,
                                  light=light, seed=seed + n)
        yield n, colour, img, truth, lay, cam, pose, light


def heldout(pf, layers: int, seed: int = 4242) -> dict:
    """A part of the renderer's space the detector was never tuned on: `Light.real` (glints,
    side-light streaks, strong vignetting) and pore-shaped defects (ellipses along the lines),
    every colour in turn. Same matching as `accuracy`."""
    from ..vision.detect import detect

    tally, per = Tally(), {}
    for _, colour, img, truth, lay, cam, pose, _ in heldout_frames(pf, layers, seed):
        det = detect(img, lay.loops, lay.z, cam, pose)
        tally.add(det, truth["defects"], truth["voids"])
        per.setdefault(colour, Tally()).add(det, truth["defects"], truth["voids"])
    out = {"heldout_layers": layers, "heldout_recall": round(tally.recall, 3), "heldout_precision": round(tally.precision, 3),
           "heldout_unjudged": tally.unjudged}
    for c, t in per.items():
        out[f"heldout_recall_{c}"], out[f"heldout_precision_{c}"] = round(t.recall, 3), round(t.precision, 3)
    return out
