"""`clp iron FILE --layer N`: the ironing G-code for one layer, to stdout."""
from __future__ import annotations

import json
import sys
from typing import TYPE_CHECKING

from ..errors import ClpError

if TYPE_CHECKING:
    from ..gcode.model import PrintFile

NAME = "iron"
HELP = "print the ironing (correction) G-code for one layer: same toolpath and Z, flow x0.2, speed x0.6"


def add_arguments(p) -> None:
    p.add_argument("file", metavar="FILE", help="the sliced G-code file (.gcode or .gcode.gz)")
    p.add_argument("--layer", type=int, required=True, metavar="N", help="1-based layer index (see `clp layers`)")
    p.add_argument("--flow", type=float, default=0.2, help="extrusion factor of the pass, in (0, 1] (default 0.2)")
    p.add_argument("--speed", type=float, default=0.6, help="feedrate factor of the pass, in (0, 1] (default 0.6)")
    p.add_argument("--objects", default="", metavar="A,B", help="objects to leave out (excluded), comma-separated")
    p.add_argument("--points", default=None, metavar="X,Y;X,Y",
                   help="local ironing: only the toolpath within --margin of these bed points")
    p.add_argument("--margin", type=float, default=3.0, help="local ironing radius in mm (default 3)")
    p.add_argument("--bed", default=None, metavar="XMIN,YMIN,XMAX,YMAX[,ZMAX]",
                   help="bed limits to check against (default: the file's bed_shape when it states one)")
    p.add_argument("--json", action="store_true", help="print {summary, gcode} as one JSON object")


def parse_points(text: str) -> list[tuple[float, float]]:
    pts = []
    for part in text.replace(" ", "").split(";"):
        if not part:
            continue
        xy = part.split(",")
        try:
            if len(xy) != 2:
                raise ValueError
            pts.append((float(xy[0]), float(xy[1])))
        except ValueError:
            raise ClpError(f"--points: {part!r} is not X,Y (write e.g. --points '120.5,98;130,101')") from None
    if not pts:
        raise ClpError("--points: no points given (write e.g. --points '120.5,98;130,101')")
    return pts


def parse_bed(text: str | None) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ClpError(f"--bed: {text!r} is not XMIN,YMIN,XMAX,YMAX[,ZMAX]") from None
    if len(vals) not in (4, 5) or vals[0] >= vals[2] or vals[1] >= vals[3]:
        raise ClpError(f"--bed: {text!r} is not XMIN,YMIN,XMAX,YMAX[,ZMAX] with XMIN<XMAX, YMIN<YMAX")
    return vals


def load(path: str) -> PrintFile:
    from ..gcode.index import index_file

    return index_file(path)


def run(args) -> int:
    from ..gcode.iron import iron_pass

    if not (0.0 < args.flow <= 1.0):
        raise ClpError(f"--flow must be in (0, 1], got {args.flow}")
    if not (0.0 < args.speed <= 1.0):
        raise ClpError(f"--speed must be in (0, 1], got {args.speed}")
    points = parse_points(args.points) if args.points is not None else None
    bed = parse_bed(args.bed)
    pf = load(args.file)
    excluded = [o for o in args.objects.split(",") if o.strip()]
    res = iron_pass(pf, args.layer, flow=args.flow, speed=args.speed, excluded=excluded, bed=bed,
                    points=points, margin=args.margin)
    if args.json:
        print(json.dumps({"summary": res.as_dict(), "gcode": res.gcode}))
    else:
        sys.stdout.write(res.gcode)
    return 0
