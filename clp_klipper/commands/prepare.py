"""`clp prepare IN [-o OUT]`: insert CAPTURE_LAYER and WIPE_Z after every layer.

With one path it edits the file in place, so it works as a slicer
post-processing script (PrusaSlicer, OrcaSlicer and SuperSlicer pass the
file's path as the last argument)."""
from __future__ import annotations

import json
import sys

from ..errors import ClpError

NAME = "prepare"
HELP = "insert the layer hooks (CAPTURE_LAYER, WIPE_Z) after every layer; with one path, edits in place"


def add_arguments(p) -> None:
    p.add_argument("file", metavar="IN", help="the sliced G-code file")
    p.add_argument("-o", "--output", metavar="OUT", default=None, help="write here instead of editing IN in place")
    p.add_argument("--no-keep", action="store_true", help="in place: do not keep the original as IN.orig")
    p.add_argument("--wipe-size", type=float, default=20.0, help="side of the Z-shaped wipe square, mm (default 20)")
    p.add_argument("--wipe-clearance", type=float, default=5.0,
                   help="gap between the wipe and the part's bounding box, mm (default 5)")
    p.add_argument("--bed", default=None, metavar="XMIN,YMIN,XMAX,YMAX",
                   help="bed limits for placing the wipe (default: the file's bed_shape when it states one)")
    p.add_argument("--calibration", metavar="CAL.yaml", default=None,
                   help="the head camera's calibration: the wipe goes where the capture pose is its stroke's start "
                        "(without it: beside the part)")
    p.add_argument("--lift", type=float, default=1.0,
                   help="the capture's height above the layer, mm, as the controller's lift_mm (default 1)")
    p.add_argument("--json", action="store_true", help="print a summary as one JSON object")


def run(args) -> int:
    from ..gcode.prepare import prepare_file
    from .iron import parse_bed

    camera = None
    if args.calibration:
        from ..vision.camera import CameraModel

        camera = CameraModel.from_yaml(args.calibration)
    if not 0.2 <= args.lift <= 20.0:
        raise ClpError(f"--lift must be between 0.2 and 20 mm, got {args.lift:g}")
    res = prepare_file(args.file, args.output, keep_original=not args.no_keep, wipe_size=args.wipe_size,
                       clearance=args.wipe_clearance, bed=parse_bed(args.bed), camera=camera, lift=args.lift)
    target = args.output or args.file
    for w in res.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if args.json:
        d = res.as_dict()
        d["output"] = target
        d["original"] = (args.file + ".orig") if (args.output is None and not args.no_keep
                                                  and not res.already_prepared) else None
        print(json.dumps(d))
    elif res.already_prepared:
        print(f"{args.file}: already prepared, left unchanged" + (f" (copied to {target})" if args.output else ""))
    else:
        p = res.plan
        where = "its corner " + str(p.start) + " the capture pose" if p.at_capture else f"{p.side} of the part"
        print(f"{target}: hooks after {res.layers} layers; wipe {p.size:g} mm square at X{p.x:g} Y{p.y:g} "
              f"({where})" + (f"; object labels: {res.scheme}" if res.scheme else ""))
        print(f"{target}: {p.placement()}")
    return 0
