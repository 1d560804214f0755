"""`clp detect IMAGE --gcode FILE --layer N --calibration CAL.yaml`: holes and gaps in one photo of a layer.

Without a head calibration (a photo to try, a measurement): `clp detect IMAGE --px-per-mm S
--region frame|POLYGON` judges a region of the photo at a known scale, and `clp detect IMAGE
--gcode FILE --layer N --register [--px-per-mm S]` finds the layer's outline in the photo
(a coarse silhouette fit, then registration) and judges it."""
from __future__ import annotations

import json
import os
import sys

from .layerio import add_layer_arguments, load_layer, parse_pose, without_excluded, write_image_atomic  # noqa: F401

NAME = "detect"
HELP = "count the holes and gaps of one layer in a photo of it (segmentation from the G-code's outline)"

# Exit status when the frame cannot be judged (black, overexposed, blurred, wrong size, layer not in view).
EXIT_CANNOT_JUDGE = 3


def add_arguments(p) -> None:
    p.add_argument("image", help="the photo of the layer (PNG/JPEG, as the head camera took it)")
    add_layer_arguments(p, required=False)
    p.add_argument("--px-per-mm", type=float, metavar="S",
                   help="a photo without a head calibration, taken straight down at S px/mm on the layer "
                        "(with --region, or with --gcode/--layer and --register: then S is a first guess, +-30 %%)")
    p.add_argument("--region", action="append", metavar="frame|X,Y X,Y ...",
                   help="with --px-per-mm: the layer is the whole photo (frame: it runs on past the frame) or this pixel polygon "
                        "(repeatable: polygons are XORed, so a polygon inside another is a hole)")
    p.add_argument("--register", action="store_true",
                   help="photo mode: find the G-code layer's outline in the photo (coarse silhouette fit, then registration)")
    p.add_argument("--no-register", action="store_true", help="do not align the outline to the photo before segmenting")
    p.add_argument("--ignore", metavar="MASK.png", help="pixels (non-zero) that are not print: drawings, clips (same size as the photo)")
    p.add_argument("--mode", choices=("fixed", "auto"), help="threshold mode (default: auto; the paper preset: fixed)")
    p.add_argument("--preset", choices=("default", "paper"), default="default",
                   help="detection preset: default, or paper (fixed threshold, its 15/300 px used as areas)")
    p.add_argument("--threshold", type=float, metavar="GRAY", help="fixed mode: gray level 0-255 below which a pixel is dark")
    p.add_argument("--margin-mm", type=float, help="mask erosion along the walls, mm (default 0.25)")
    p.add_argument("--min-defect-mm", type=float, help="smallest defect, equivalent diameter mm (default 0.5 x nozzle)")
    p.add_argument("--max-defect-mm", type=float, help="largest defect, equivalent diameter mm (default 20 x nozzle)")
    p.add_argument("--coverage", action="store_true",
                   help="judge only where the layer's own lines were laid (layers with sparse infill)")
    p.add_argument("--lines", choices=("photo", "none"), default="photo",
                   help="photo mode with --region: read the layer's lines off the photo's spectrum for the groove "
                        "(under-extrusion) test (default), or none")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--annotate", metavar="OUT.png", help="write the layer's region with the contour, mask edge and numbered defects")


def settings_from(args, nozzle: float):
    from ..errors import ClpError
    from ..vision.detect import DetectSettings

    over = {"nozzle_mm": nozzle}
    for key in ("mode", "threshold", "margin_mm", "min_defect_mm", "max_defect_mm"):
        v = getattr(args, key, None)
        if v is not None:
            over[key] = v
    try:
        return DetectSettings.preset(args.preset, **over)
    except (ValueError, TypeError) as exc:
        raise ClpError(f"bad detection settings: {exc}") from None


def _read_image(path: str, flags):
    import cv2
    from ..errors import ClpError

    if not os.path.isfile(path):
        raise ClpError(f"image {path} not found")
    img = cv2.imread(path, flags)
    if img is None:
        raise ClpError(f"cannot read {path} as an image (PNG or JPEG expected)")
    return img


def _ignore_mask(args, img):
    if not getattr(args, "ignore", None):
        return None
    import cv2
    from ..errors import ClpError

    m = _read_image(args.ignore, cv2.IMREAD_GRAYSCALE)
    if m.shape[:2] != img.shape[:2]:
        raise ClpError(f"--ignore {args.ignore} is {m.shape[1]}x{m.shape[0]}, the photo {img.shape[1]}x{img.shape[0]}")
    return m


def run(args) -> int:
    import cv2
    from ..errors import ClpError
    from ..vision.detect import annotate, detect

    img = _read_image(args.image, cv2.IMREAD_COLOR)
    if args.px_per_mm is not None or args.region or (args.register and not args.calibration):
        return _run_photo(args, img)
    for need in ("gcode", "layer", "calibration"):
        if getattr(args, need) is None:
            raise ClpError(f"--{need} is needed (or judge a photo without a calibration: --px-per-mm S --region frame)")
    pf, layer, cam, pose, plan = load_layer(args)
    settings = settings_from(args, pf.nozzle_diameter)
    coverage = None
    if args.coverage:
        from ..gcode.moves import layer_moves

        coverage = without_excluded(layer_moves(pf, layer), args.exclude)
    det = detect(img, layer.loops, layer.z, cam, pose, settings, excluded=args.exclude, keep_arrays=bool(args.annotate),
                 coverage=coverage, layer_height=layer.height, filament_diameter=pf.filament_diameter,
                 ignore=_ignore_mask(args, img), register=False if args.no_register else None)
    out = det.to_dict()
    out.update(image=args.image, layer=layer.index, layer_z=layer.z)
    notes = []
    if plan is not None and len(plan.views) > 1:
        notes.append(f"the layer needs {len(plan.views)} frames at this camera's field of view; this judged the part in view")
    if out["defects"] and det.segmentation is not None and not det.segmentation.in_frame:
        notes.append("part of the layer lies outside the frame")
    if notes:
        out["notes"] = notes
    if args.annotate:
        write_image_atomic(args.annotate, annotate(img, det))
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        _print_human(out, det)
    return 0 if det.judged else EXIT_CANNOT_JUDGE


def _run_photo(args, img) -> int:
    """A photo without a head calibration: a region at a known scale, or a G-code layer found in it."""
    import numpy as np

    from ..errors import ClpError
    from ..gcode.model import Loop
    from ..vision.detect import annotate, detect
    from ..vision.photo import frame_region, parse_polygon, photo_camera, px_to_mm, region_loops

    h, w = img.shape[:2]
    if args.region and args.gcode:
        raise ClpError("give either --region or --gcode/--layer (with --register), not both")
    if args.region:
        if args.px_per_mm is None:
            raise ClpError("--region needs --px-per-mm S (the photo's scale on the layer)")
        try:
            polys = []
            for r in args.region:
                polys += frame_region((w, h)) if r.strip().lower() == "frame" else [parse_polygon(r)]
            cam, pose, z = photo_camera(w, h, args.px_per_mm)
            loops = region_loops(polys, (w, h), args.px_per_mm)
        except ValueError as exc:
            raise ClpError(f"bad region: {exc}") from None
        register, placement, layer_info = False, None, {}
        nozzle, height = 0.4, 0.2
        coverage, lines = None, None
        if args.lines == "photo":
            from ..vision.grooves import photo_lines
            from ..vision.segment import xor_fill

            lines = photo_lines(img, xor_fill(polys, (0, 0, w, h)), args.px_per_mm)
    else:
        if args.gcode is None or args.layer is None:
            raise ClpError("photo mode needs --region frame|POLYGON, or --gcode FILE --layer N --register")
        if not args.register:
            raise ClpError("a photo without a calibration shows the G-code layer nowhere known: add --register "
                           "(coarse silhouette fit, then registration), or give --calibration")
        from ..gcode.index import index_file
        from ..vision.register import coarse_fit
        from ..vision.segment import outer_loops

        pf = index_file(args.gcode)
        lay = pf.layer(args.layer)
        use = outer_loops(lay.loops, args.exclude)
        if not use:
            raise ClpError(f"layer {args.layer} has no outline loops to find in the photo (see `clp layers {args.gcode}`)")
        placement = coarse_fit(img, use, args.px_per_mm)
        if placement.score <= 0:
            msg = "the layer's outline does not fit in the photo at any scale searched (photo smaller than the outline?)"
            if args.json:
                print(json.dumps({"count": None, "judged": False, "quality": msg, "image": args.image, "photo_mode": True}, indent=2))
            else:
                print(f"{args.image}: not judged: {msg}")
            return EXIT_CANNOT_JUDGE
        cam, pose, z = photo_camera(w, h, placement.px_per_mm)

        def placed(xy):
            return px_to_mm(placement.to_px(xy), (w, h), placement.px_per_mm)

        loops = [Loop(placed(lp.points), lp.object, lp.source) for lp in use]
        register, layer_info, nozzle, height = None, {"layer": lay.index, "layer_z": lay.z}, pf.nozzle_diameter, lay.height
        coverage, lines = None, None
        if args.coverage:      # the layer's own moves, placed on the photo as its outline was
            from ..gcode.moves import layer_moves
            from ..vision.render import Strokes

            mv = Strokes.of(without_excluded(layer_moves(pf, lay), args.exclude))
            a, b = placed(np.column_stack([mv.x0, mv.y0])), placed(np.column_stack([mv.x1, mv.y1]))
            coverage = Strokes(a[:, 0], a[:, 1], b[:, 0], b[:, 1], mv.e, mv.width)
    settings = settings_from(args, nozzle)
    det = detect(img, loops, z, cam, pose, settings, keep_arrays=bool(args.annotate), ignore=_ignore_mask(args, img),
                 register=False if args.no_register else register, coverage=coverage, lines=None if lines is None else lines.strokes,
                 layer_height=height)
    out = det.to_dict()
    out.update(image=args.image, photo_mode=True, **layer_info)
    if lines is not None:
        out["photo_lines"] = lines.to_dict()
    if placement is not None:
        out["placement"] = placement.to_dict()
        out["notes"] = ["positions are in the photo's own frame (mm from its centre, y up), not the printer's"]
    if args.annotate:
        write_image_atomic(args.annotate, annotate(img, det))
    if args.json:
        print(json.dumps(out, indent=2))
    elif not det.judged:
        print(f"{args.image}: not judged: {det.quality}")
    else:
        print(f"{args.image}: {det.count} defect(s), mode {det.mode}, {out['px_per_mm']} px/mm, {out['elapsed_ms']} ms")
        for i, d in enumerate(out["defects"], 1):
            print(f"  {i:3d}  at px {d['centroid_px'][0]:.0f},{d['centroid_px'][1]:.0f}   {d['area_mm2']:7.3f} mm2  {d['size_mm']:.2f} mm")
        u = out.get("underextrusion")
        if u:
            state = "UNDER-EXTRUDED" if u["flagged"] else "not under-extruded"
            print(f"  grooves between the lines: depth {u['depth']:.2f} (cut-off {u['cutoff']:g}): {state}"
                  + (f", weight {u['weight']}" if u["flagged"] else ""))
    return 0 if det.judged else EXIT_CANNOT_JUDGE


def _print_human(out: dict, det) -> None:
    pose = ", ".join(f"{v:g}" for v in out["pose"])
    if not det.judged:
        print(f"layer {out['layer']} (z {out['layer_z']:g}): cannot judge: {out['quality']}")
        return
    print(f"layer {out['layer']} (z {out['layer_z']:g}), pose {pose}: {out['count']} defect(s), mode {out['mode']}, "
          f"threshold {out['threshold']}, {out['px_per_mm']} px/mm, {out['elapsed_ms']} ms")
    for i, d in enumerate(out["defects"], 1):
        print(f"  {i:3d}  x {d['x_mm']:8.2f}  y {d['y_mm']:8.2f} mm   {d['area_mm2']:7.3f} mm2  {d['area_px']:6d} px"
              f"   at px {d['centroid_px'][0]:.0f},{d['centroid_px'][1]:.0f}")
    for n in out.get("notes", []):
        print(f"  note: {n}")
    sys.stdout.flush()
