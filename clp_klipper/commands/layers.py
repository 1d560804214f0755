"""`clp layers FILE [--json]`: the layer model of a print file."""
from __future__ import annotations

import json
import sys

from ..gcode.index import index_file

NAME = "layers"
HELP = "per layer: index, z, height, lines, external-perimeter loops, bbox, estimated time"


def add_arguments(p) -> None:
    p.add_argument("file", metavar="FILE", help="G-code file (.gcode or .gcode.gz)")
    p.add_argument("--json", action="store_true", help="print one JSON object (for scripts)")
    p.add_argument("--calibration", metavar="CAL.yaml", default=None,
                   help="an unprepared file: where clp prepare would put the wipe for this camera, and why")
    p.add_argument("--lift", type=float, default=1.0, help="the capture's height above the layer, mm (default 1)")


def summary(pf) -> dict:
    """The layer table; a prepared file's also says where its wipe went ("wipe": at the capture
    pose, or beside the part and why)."""
    from ..gcode.prepare import placement_line

    wipe = placement_line(pf.data) if pf.prepared and pf.data is not None else None
    return {
        **({"wipe": wipe} if wipe else {}),
        "slicer": pf.slicer,
        "e_mode": pf.e_mode,
        "total_time_s": round(pf.total_time_s, 1),
        "layers": [
            {"index": L.index, "z": L.z, "height": L.height, "lines": L.line_end - L.line_start + 1,
             "perimeter_loops": len(L.loops), "bbox": list(L.bbox) if L.bbox else None,
             "time_s": round(L.time_s, 1), "objects": list(L.objects)}
            for L in pf.layers
        ],
    }


def run(args) -> int:
    pf = index_file(args.file)
    doc = summary(pf)
    if "wipe" not in doc and getattr(args, "calibration", None):
        from ..errors import ClpError
        from ..gcode.wipe import plan_wipe
        from ..vision.camera import CameraModel

        try:
            doc["wipe"] = plan_wipe(pf, camera=CameraModel.from_yaml(args.calibration), lift=args.lift).placement()
        except ClpError as exc:
            doc["wipe"] = f"no wipe: {exc}"
    out = sys.stdout
    if args.json:
        json.dump(doc, out)
        out.write("\n")
        for w in pf.warnings:
            sys.stderr.write(f"note: {w}\n")
        return 0
    out.write(f"{args.file}: {pf.slicer} ({pf.dialect}), {pf.e_mode} E, {len(pf.layers)} layers, "
              f"{pf.line_count} lines, estimated {_hms(pf.total_time_s)}\n")
    out.write(f"{'layer':>5} {'z':>8} {'height':>6} {'lines':>6} {'loops':>5} {'time':>8}  bbox / objects\n")
    for L in doc["layers"]:
        bb = "-" if L["bbox"] is None else "{:.1f},{:.1f} .. {:.1f},{:.1f}".format(*L["bbox"])
        objs = f"  [{', '.join(L['objects'])}]" if L["objects"] else ""
        out.write(f"{L['index']:>5} {L['z']:>8.3f} {L['height']:>6.3f} {L['lines']:>6} {L['perimeter_loops']:>5} "
                  f"{L['time_s']:>7.1f}s  {bb}{objs}\n")
    if doc.get("wipe"):
        out.write(f"wipe: {doc['wipe']}\n")
    for w in pf.warnings:
        out.write(f"note: {w}\n")
    return 0


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h {s % 3600 // 60:02d}m {s % 60:02d}s"
