"""Do two checkouts of the vision core give the same results? (a speed change must not change them)

    python tools/vision_same.py BASE_DIR NEW_DIR [--layers N] [--python PY]

BASE_DIR and NEW_DIR each hold a `clp_klipper` package (e.g. one extracted with
`git archive <commit> clp_klipper | tar -x -C /tmp/base`). Each is run in its own process on
the same inputs: the speed benchmark's 4K frame; rendered bellows layers of every colour
(random light, a distorting lens every 4th, 0-5 defects, thin seams, `Light.real` pores, the
outline moved by 0.5 mm / 1 degree), judged in auto (registration on and off), fixed and
`paper` modes, with and without the layer's lines (coverage); and the real photos of
../shared/real-photos as the `vision-real` benchmark judges them (pores at 25, 40 and 60 px/mm,
fig1A plain and moved, registered and not, the first layer after its silhouette fit).
`register()` is compared on its own too. Compared: counts, verdicts, every defect's and gap's
position, area, box, the registration's correction and fit (raw floats, tolerance --tol), the
label images (keep_arrays) and the inputs' hashes. Exit status 1 on any difference.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import pickle
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))


# ---- run inside one checkout -------------------------------------------------------------
def _raw(det) -> dict:
    """Everything a detection decides, unrounded (no timings)."""
    out = {"count": det.count, "judged": det.judged, "quality": det.quality, "mode": det.mode,
           "threshold": det.threshold, "threshold_ratio": det.threshold_ratio, "px_per_mm": det.px_per_mm,
           "roi": list(det.roi), "mask_px": det.mask_px, "holes": det.holes,
           "brightness": dict(det.brightness), "normal_look": det.normal_look,
           "defects": [[*d.centroid_px, d.x_mm, d.y_mm, d.area_px, d.area_mm2, *d.bbox_px, *d.bbox_mm] for d in det.defects],
           "gaps": [[*g.centroid_px, g.x_mm, g.y_mm, g.length_mm, g.width_mm, g.angle_deg, g.weight, *g.bbox_px]
                    for g in det.gaps]}
    if det.registration is not None:
        out["registration"] = {k: v for k, v in det.registration.items() if k != "elapsed_ms"}
    for name in ("labels", "dark"):
        a = getattr(det, name, None)
        if a is not None:
            out[name + "_sha"] = hashlib.sha1(a.tobytes()).hexdigest()
    seg = getattr(det, "segmentation", None)
    if seg is not None and seg.mask.size:
        out["mask_sha"] = hashlib.sha1(seg.mask.tobytes()).hexdigest()
    return out


def _reg_raw(reg) -> dict:
    return {k: getattr(reg, k) for k in ("dx_px", "dy_px", "deg", "scale", "centre_px", "fit", "ok", "dx_mm", "dy_mm",
                                          "bed_deg", "note")}


def _sha(img) -> str:
    return hashlib.sha1(img.tobytes()).hexdigest()


def rendered_cases(layers: int):
    """(name, image, loops, z, camera, pose, extra detect kwargs list)."""
    import numpy as np

    from clp_klipper.bench.vision import bellows_file, sparse_moves
    from clp_klipper.bench.vision_real import transform_loops
    from clp_klipper.gcode.moves import layer_moves
    from clp_klipper.vision.camera import CameraModel
    from clp_klipper.vision.pose import capture_pose
    from clp_klipper.vision.render import COLOURS, DefectSpec, Light, render_layer

    pf = bellows_file(0.2)
    plain = CameraModel.example()
    lens = CameraModel(plain.image_size, plain.camera_matrix, np.array([-0.08, 0.02, 0.0005, -0.0005, 0.0]),
                       plain.T_camera_nozzle)
    # the speed benchmark's frame
    lay = max(pf.layers[1:], key=lambda L: (len(L.loops), sum(len(lp.points) for lp in L.loops)))
    pose = capture_pose(lay.bbox, lay.z, plain)
    img, _ = render_layer(plain, pose, lay.z, layer_moves(pf, lay), below=layer_moves(pf, pf.layer(lay.index - 1)),
                          height=lay.height, defects=3, seed=11)
    yield "speed", img, lay.loops, lay.z, plain, pose, layer_moves(pf, lay)
    rng = np.random.default_rng(2024)
    colours = list(COLOURS)
    solid = [L.index for L in pf.layers[1:] if not sparse_moves(layer_moves(pf, L))]
    sparse = [L.index for L in pf.layers[1:] if L.index not in solid]
    for n in range(layers):
        kind = ("random", "random", "seam", "real", "moved", "sparse")[n % 6]
        pool = sparse if kind == "sparse" and sparse else solid
        idx = int(pool[int(rng.integers(len(pool)))])
        lay = pf.layer(idx)
        mv, below = layer_moves(pf, lay), layer_moves(pf, pf.layer(idx - 1))
        cam = lens if n % 4 == 3 else plain
        colour = colours[n % len(colours)]
        pose = capture_pose(lay.bbox, lay.z, cam)
        loops = lay.loops
        if kind == "seam":
            L = np.hypot(mv.x1 - mv.x0, mv.y1 - mv.y0)
            ok = np.nonzero((mv.e > 0) & (L > 4.0))[0]
            specs = []
            for _ in range(2 if len(ok) else 0):
                k = int(ok[int(rng.integers(len(ok)))])
                t = rng.uniform(0.3, 0.7)
                ux, uy = (mv.x1[k] - mv.x0[k]) / L[k], (mv.y1[k] - mv.y0[k]) / L[k]
                cx, cy = mv.x0[k] + t * (mv.x1[k] - mv.x0[k]) - uy * 0.225, mv.y0[k] + t * (mv.y1[k] - mv.y0[k]) + ux * 0.225
                specs.append(DefectSpec(float(cx), float(cy), float(min(rng.uniform(1.5, 6.0), L[k] - 1.0)), "seam",
                                        angle_deg=math.degrees(math.atan2(uy, ux)), width_mm=float(rng.uniform(0.1, 0.25))))
            img, _ = render_layer(cam, pose, lay.z, mv, below=below, height=lay.height, defects=specs, colour=colour,
                                  light=Light.random(rng), seed=77 + n)
        elif kind == "real":
            _, t0 = render_layer(cam, pose, lay.z, mv, below=below, height=lay.height, defects=int(rng.integers(1, 5)),
                                 defect_size=(0.4, 2.5), seed=4242 + n, full_frame=False)
            specs = [DefectSpec(d["x_mm"], d["y_mm"], d["size_mm"], "pore") for d in t0["defects"]]
            img, _ = render_layer(cam, pose, lay.z, mv, below=below, height=lay.height, defects=specs, colour=colour,
                                  light=Light.real(rng), seed=4242 + n)
        else:
            img, _ = render_layer(cam, pose, lay.z, mv, below=below, height=lay.height, defects=int(rng.integers(0, 6)),
                                  colour=colour, light=Light.random(rng), seed=2024 + n)
            if kind == "moved":
                a = rng.uniform(0, 2 * math.pi)
                loops = transform_loops(lay.loops, 0.5 * math.cos(a), 0.5 * math.sin(a), 1.0 if n % 2 else -1.0)
        yield f"{kind}{n}_L{idx}_{colour}", img, loops, lay.z, cam, pose, mv


def run_here(out_path: str, layers: int) -> None:
    import cv2
    import numpy as np

    from clp_klipper.bench import vision_real as vr
    from clp_klipper.vision.detect import DetectSettings, detect
    from clp_klipper.vision.register import RegisterSettings, register

    cv2.setNumThreads(1)
    res: dict = {}
    modes = {"auto": DetectSettings(), "fixed": DetectSettings(mode="fixed"), "paper": DetectSettings.preset("paper")}
    for name, img, loops, z, cam, pose, mv in rendered_cases(layers):
        r = {"input": _sha(img)}
        for m, s in modes.items():
            r[m] = _raw(detect(img, loops, z, cam, pose, s))
        r["auto_noreg"] = _raw(detect(img, loops, z, cam, pose, register=False, keep_arrays=True))
        r["auto_cov"] = _raw(detect(img, loops, z, cam, pose, coverage=mv, keep_arrays=True))
        r["register"] = _reg_raw(register(img, loops, z, cam, pose))
        res[name] = r
    root = vr.photos_dir()
    if root is not None:
        for n in vr.PORES:
            for ppm in (vr.PORES_PX_PER_MM, 40.0, 60.0):
                img = cv2.imread(str(root / "pores" / f"sample_{n}_raw.jpg"), cv2.IMREAD_COLOR)
                scale = ppm / vr.PORES_PX_PER_MM
                if scale != 1.0:
                    img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
                h, w = img.shape[:2]
                from clp_klipper.vision.photo import frame_region, photo_camera, region_loops

                cam, pose, z = photo_camera(w, h, ppm)
                loops = region_loops(frame_region((w, h)), (w, h), ppm)
                r = {"input": _sha(img), "auto": _raw(detect(img, loops, z, cam, pose, keep_arrays=True, register=False)),
                     "fixed": _raw(detect(img, loops, z, cam, pose, DetectSettings(mode="fixed"), register=False)),
                     "score": vr.pores_case(root, n, scale=scale)}
                res[f"pores{n}_at{int(ppm)}"] = r
        img, loops, ignore, truth, ppm = vr.fig1A_inputs(root)
        h, w = img.shape[:2]
        from clp_klipper.vision.photo import photo_camera

        cam, pose, z = photo_camera(w, h, ppm)
        offs = [(0, 0, 0)] + [(0.5 * math.cos(a), 0.5 * math.sin(a), 0.0) for a in np.arange(8) * math.pi / 4] + \
            [(0, 0, 1.0), (0, 0, -1.0)]
        for i, (dx, dy, deg) in enumerate(offs):
            lp = vr.transform_loops(loops, dx, dy, deg) if (dx or dy or deg) else loops
            r = {"input": _sha(img)}
            for m, s in (("auto", None), ("fixed", DetectSettings(mode="fixed"))):
                r[m] = _raw(detect(img, lp, z, cam, pose, s, keep_arrays=True, ignore=ignore, register=False))
                r[m + "_reg"] = _raw(detect(img, lp, z, cam, pose, s, keep_arrays=True, ignore=ignore,
                                            register=RegisterSettings(edge_mm=0.0)))
            r["register"] = _reg_raw(register(img, lp, z, cam, pose, RegisterSettings(edge_mm=0.0)))
            r["score"] = vr.fig1A_case(root, None, dx, dy, deg, register=True)
            res[f"fig1A_{i}"] = r
        fl = vr.first_layer_case(root)
        res["first_layer"] = {k: v for k, v in fl.items() if k != "placement"}
        res["first_layer"]["placement"] = {k: v for k, v in fl["placement"].items() if k != "elapsed_ms"}
        if fl.get("registration"):
            res["first_layer"]["registration"] = {k: v for k, v in fl["registration"].items() if k != "elapsed_ms"}
    with open(out_path, "wb") as fh:
        pickle.dump(res, fh)


TIMINGS = {"ms", "elapsed_ms"}      # keys that are timings, never compared


# ---- compare -------------------------------------------------------------------------------
def diff(a, b, tol: float, path: str = "", out: list | None = None, worst: list | None = None) -> list:
    out = [] if out is None else out
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            if k in TIMINGS:
                continue
            if k not in a or k not in b:
                out.append(f"{path}.{k}: only in {'new' if k not in a else 'base'}")
            else:
                diff(a[k], b[k], tol, f"{path}.{k}", out, worst)
    elif isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            out.append(f"{path}: length {len(a)} vs {len(b)}")
        else:
            for i, (x, y) in enumerate(zip(a, b)):
                diff(x, y, tol, f"{path}[{i}]", out, worst)
    elif isinstance(a, float) or isinstance(b, float):
        try:
            fa, fb = float(a), float(b)
        except (TypeError, ValueError):
            out.append(f"{path}: {a!r} vs {b!r}")
            return out
        d = abs(fa - fb) if not (math.isnan(fa) and math.isnan(fb)) else 0.0
        if worst is not None and d > worst[0]:
            worst[:] = [d, path]
        if d > tol * max(1.0, abs(fa)):
            out.append(f"{path}: {fa!r} vs {fb!r}")
    elif a != b:
        out.append(f"{path}: {a!r} vs {b!r}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("base")
    ap.add_argument("new")
    ap.add_argument("--layers", type=int, default=36, help="rendered layers (default 36)")
    ap.add_argument("--tol", type=float, default=1e-9, help="relative float tolerance (default 1e-9)")
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--photos", default=os.environ.get("CLP_REAL_PHOTOS") or os.path.join(HERE, "..", "..", "shared", "real-photos"),
                    help="the real photos (default $CLP_REAL_PHOTOS or ../shared/real-photos)")
    ap.add_argument("--no-photos", action="store_true", help="compare rendered layers only (the photo cases are dropped)")
    ap.add_argument("--base-cache", help="keep the base's results in this file and reuse them")
    ap.add_argument("--_run", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._run:
        run_here(a._run, a.layers)
        return 0
    if not a.no_photos and not os.path.isfile(os.path.join(a.photos, "README.md")):
        # without them the photo cases would silently drop out of the comparison
        print(f"vision_same: the real photos are not at {a.photos}: give --photos DIR, or --no-photos", file=sys.stderr)
        return 2
    if a.no_photos:
        a.photos = os.path.join(tempfile.gettempdir(), "no-real-photos-here")
    tmp = tempfile.mkdtemp(prefix="vision-same-")
    outs = []
    for tag, d in (("base", a.base), ("new", a.new)):
        p = os.path.join(tmp, tag + ".pkl")
        if tag == "base" and a.base_cache:
            p = a.base_cache
            if os.path.exists(p):
                with open(p, "rb") as fh:
                    outs.append(pickle.load(fh))
                continue
        env = dict(os.environ, PYTHONPATH=os.path.abspath(d), CLP_REAL_PHOTOS=os.path.abspath(a.photos))
        subprocess.run([a.python, os.path.abspath(__file__), a.base, a.new, "--layers", str(a.layers), "--_run", p],
                       env=env, check=True, cwd=os.path.abspath(d))
        with open(p, "rb") as fh:
            outs.append(pickle.load(fh))
    base, new = outs
    worst = [0.0, ""]
    problems = diff(base, new, a.tol, worst=worst)
    judged = sum(1 for c in base.values() for v in c.values() if isinstance(v, dict) and v.get("judged"))
    dets = sum(len(v.get("defects") or []) + len(v.get("gaps") or []) for c in base.values() for v in c.values()
               if isinstance(v, dict) and isinstance(v.get("gaps", []), list))
    print(json.dumps({"cases": len(base), "judged_detections": judged, "defects_and_gaps": dets,
                      "differences": len(problems), "largest_float_difference": worst[0], "at": worst[1]}))
    for p in problems[:60]:
        print("  " + p)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
