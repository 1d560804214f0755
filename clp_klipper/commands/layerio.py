"""What `clp detect` and `clp render` share: the layer's arguments and loading (file,
layer, calibration, capture pose), the moves without excluded objects, and an atomic image
write. One module both import, so neither command imports the other."""
from __future__ import annotations

import os

import numpy as np


def add_layer_arguments(p, required: bool = True) -> None:
    p.add_argument("--gcode", required=required, metavar="FILE", help="the sliced G-code the layer comes from")
    p.add_argument("--layer", required=required, type=int, metavar="N", help="layer number (1-based, as `clp layers` lists them)")
    p.add_argument("--calibration", required=required, metavar="CAL.yaml", help="camera calibration (config/camera.example.yaml)")
    p.add_argument("--pose", metavar="X,Y,Z", help="nozzle position at capture (default: the capture pose for the layer)")
    p.add_argument("--lift", type=float, default=1.0, help="capture lift above the layer when computing the pose, mm (default 1)")
    p.add_argument("--exclude", action="append", default=[], metavar="OBJECT", help="an object excluded during the print (repeatable)")


def parse_pose(text: str) -> tuple[float, ...]:
    from ..errors import ClpError

    try:
        vals = [float(v) for v in text.replace(" ", "").split(",")]
    except ValueError:
        vals = []
    if len(vals) != 3:
        raise ClpError(f"--pose must be X,Y,Z in mm (e.g. 125,140,9.2), got {text!r}")
    return tuple(vals)


def load_layer(args):
    """(PrintFile, Layer, CameraModel, pose, plan) from the common arguments."""
    from ..ports import BedLimits
    from ..errors import ClpError
    from ..gcode.index import index_file
    from ..vision.camera import CameraModel
    from ..vision.pose import plan_capture

    cam = CameraModel.from_yaml(args.calibration)
    pf = index_file(args.gcode)
    layer = pf.layer(args.layer)
    if not layer.loops:
        raise ClpError(f"layer {args.layer} has no external-perimeter loops to segment (see `clp layers {args.gcode}`)")
    plan = None
    if args.pose:
        pose = parse_pose(args.pose)
        if pose[2] <= layer.z:
            raise ClpError(f"--pose Z {pose[2]} is not above the layer (z {layer.z}): the nozzle would be in the part")
    else:
        if layer.bbox is None:
            raise ClpError(f"layer {args.layer} has no extrusion: give --pose")
        bed = BedLimits(*pf.bed) if pf.bed else None
        if args.lift <= 0:
            raise ClpError("--lift must be > 0 mm")
        try:
            plan = plan_capture(layer.bbox, layer.z, cam, bed, lift=args.lift)
        except ValueError as exc:
            raise ClpError(f"no capture pose for layer {args.layer}: {exc}") from None
        pose = plan.views[0].nozzle if len(plan.views) == 1 else _centre_pose(layer, cam, bed, args.lift)
    return pf, layer, cam, tuple(float(v) for v in pose), plan


def _centre_pose(layer, cam, bed, lift):
    from ..vision.pose import capture_pose

    return capture_pose(layer.bbox, layer.z, cam, bed, lift)


def write_image_atomic(path: str, img) -> None:
    import cv2
    from ..errors import ClpError

    root, ext = os.path.splitext(path)
    tmp = f"{root}.tmp{os.getpid()}{ext or '.png'}"
    try:
        ok = cv2.imwrite(tmp, img)
    except cv2.error as exc:
        ok = False
        msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else "OpenCV error"
    else:
        msg = "unsupported image type or folder not writable"
    if not ok:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise ClpError(f"cannot write {path}: {msg} (use a .png or .jpg name in an existing folder)")
    os.replace(tmp, path)


def without_excluded(moves, excluded):
    """Moves of objects excluded during the print are not printed, so not drawn."""
    if not excluded or getattr(moves, "object", None) is None:
        return moves
    from ..vision.render import Strokes

    keep = np.array([o not in set(excluded) for o in moves.object], bool) if len(moves) else np.zeros(0, bool)
    st = Strokes.of(moves)
    return Strokes(st.x0[keep], st.y0[keep], st.x1[keep], st.y1[keep], st.e[keep])

