"""`clp render --gcode FILE --layer N --calibration CAL.yaml -o IMG --truth T.json`: what the head camera would see."""
from __future__ import annotations

import json
import os

import numpy as np

from .layerio import add_layer_arguments, load_layer, without_excluded, write_image_atomic

NAME = "render"
HELP = "render the head camera's photo of a layer (with random holes and gaps) and its ground truth"


def add_arguments(p) -> None:
    add_layer_arguments(p)
    p.add_argument("--defects", type=int, default=0, metavar="COUNT", help="random holes and gaps to inject (default 0)")
    p.add_argument("--defect-size", default="0.4,8", metavar="MIN,MAX", help="defect size range, mm (default 0.4,8)")
    p.add_argument("--colour", "--color", default="white", metavar="NAME|#rrggbb",
                   help="filament colour: white, grey, black, red, blue, green, yellow, orange, natural (translucent) or #rrggbb")
    p.add_argument("--light", choices=("even", "random", "real"), default="even",
                   help="even light; random gain/gradient/vignetting/noise/blur from the seed; or real: like real photos (glints, side-light streaks, strong vignetting)")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same image)")
    p.add_argument("-o", "--output", required=True, metavar="IMG", help="image to write (.png recommended)")
    p.add_argument("--truth", metavar="TRUTH.json", help="write the ground truth (defects: x_mm, y_mm, size_mm, centroid_px)")


def _size_range(text: str) -> tuple[float, float]:
    from ..errors import ClpError

    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise ClpError(f"--defect-size must be MIN,MAX in mm (e.g. 0.4,8), got {text!r}") from None
    if not 0 < lo <= hi <= 50:
        raise ClpError(f"--defect-size needs 0 < MIN <= MAX <= 50 mm, got {lo},{hi}")
    return lo, hi


def run(args) -> int:
    from ..errors import ClpError
    from ..gcode.moves import layer_moves
    from ..vision.render import Light, filament, render_layer

    if args.defects < 0 or args.defects > 200:
        raise ClpError("--defects must be 0..200")
    size = _size_range(args.defect_size)
    try:
        fil = filament(args.colour)
    except ValueError as exc:
        raise ClpError(str(exc)) from None
    pf, layer, cam, pose, _plan = load_layer(args)
    strokes = layer_moves(pf, layer)
    below = layer_moves(pf, pf.layer(layer.index - 1)) if layer.index > 1 else None
    rng = np.random.default_rng(args.seed + 7)
    light = Light.random(rng) if args.light == "random" else Light.real(rng) if args.light == "real" else Light()
    try:
        img, truth = render_layer(cam, pose, layer.z, without_excluded(strokes, args.exclude), height=layer.height,
                                  below=without_excluded(below, args.exclude) if below is not None else None,
                                  filament_diameter=pf.filament_diameter, nozzle_mm=pf.nozzle_diameter,
                                  defects=args.defects, defect_size=size, colour=fil, light=light, seed=args.seed)
    except ValueError as exc:
        raise ClpError(f"cannot render layer {layer.index}: {exc}") from None
    truth.update(layer=layer.index, layer_z=layer.z, gcode=os.path.abspath(args.gcode))
    write_image_atomic(args.output, img)
    if args.truth:
        tmp = f"{args.truth}.tmp{os.getpid()}"
        try:
            with open(tmp, "w", encoding="utf-8") as fh:
                json.dump(truth, fh, indent=2)
            os.replace(tmp, args.truth)
        except OSError as exc:
            raise ClpError(f"cannot write {args.truth}: {exc.strerror}") from None
    n = len(truth["defects"])
    msg = f"wrote {args.output}: layer {layer.index} (z {layer.z:g}), pose {', '.join(f'{v:g}' for v in pose)}, {fil.name}, {n} defect(s)"
    if n < args.defects:
        msg += f" ({args.defects - n} did not fit inside the layer)"
    print(msg)
    return 0
