"""`clp calibrate board|intrinsics|extrinsics|check`: calibrate the head camera on the printer.

    clp calibrate board -o board                      printable board (board.png + board.pdf, true scale)
    clp calibrate intrinsics IMG... -o cal.yaml       camera matrix + distortion from 10+ board views
    clp calibrate extrinsics target -o target.gcode --poses poses.json    the printed target + capture poses
    clp calibrate extrinsics solve --calibration cal.yaml --poses poses.json IMG...   T_camera_nozzle
    clp calibrate check IMG --calibration cal.yaml --pose X,Y,Z --target poses.json   overlay + px/mm
docs/calibration.md walks through it on Klipper and on Marlin.
"""
from __future__ import annotations

import asyncio
import contextlib
import datetime as _dt
import json
import os
import sys

import numpy as np

from ..errors import CalibrationError, ClpError
from ..gcode.target import PrintSettings, check_target_on_bed, target_gcode
from ..vision import calibrate as cal
from ..vision.camera import CameraModel, look_down_T_CN

NAME = "calibrate"
HELP = "calibrate the head camera: printable board, intrinsics, camera-to-nozzle transform, check overlay"

DEFAULT_OFFSET = (0.0, -40.0, 55.0)   # a rough camera position in the nozzle frame (mm) until extrinsics run


# ---- argument helpers ------------------------------------------------

def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        raise ClpError(f"{what} must be {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n or not all(np.isfinite(vals)):
        raise ClpError(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return vals


def _grid(text: str, what: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ClpError(f"{what} must look like 10x7, got {text!r}") from None
    return a, b


def _board_args(p) -> None:
    p.add_argument("--type", choices=("checker", "charuco"), default="checker", help="board type (default checker)")
    p.add_argument("--squares", default="10x7", metavar="COLSxROWS", help="squares across x down (default 10x7)")
    p.add_argument("--square-mm", type=float, default=6.0, help="printed square size in mm (default 6)")
    p.add_argument("--marker-mm", type=float, default=None, help="charuco marker size (default 0.75 x square)")
    p.add_argument("--dictionary", default="4x4_50", choices=sorted(cal.DICTIONARIES), help="charuco dictionary")


def _board_spec(a) -> cal.BoardSpec:
    cols, rows = _grid(a.squares, "--squares")
    return cal.BoardSpec(a.type, cols, rows, a.square_mm, a.marker_mm or 0.75 * a.square_mm, a.dictionary)


def _read_image(path: str):
    import cv2

    if not os.path.isfile(path):
        raise ClpError(f"image {path} not found")
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    return img  # None when unreadable: reported per image


def _write_atomic(path: str, data: bytes | str) -> None:
    """The one atomic write (temp file in the folder, fsync, replace): text as UTF-8."""
    from pathlib import Path

    from ..gcode.prepare import atomic_write

    atomic_write(Path(path), data.encode("utf-8") if isinstance(data, str) else data)


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


def _meta(model: CameraModel) -> dict:
    m = model.extra.get("calibration")
    if not isinstance(m, dict):
        m = {}
        model.extra["calibration"] = m
    return m


# ---- parser ----------------------------------------------------------

def add_arguments(p) -> None:
    sub = p.add_subparsers(dest="calibrate_command", metavar="STEP")

    b = sub.add_parser("board", help="write a printable calibration board (PNG and PDF at true scale)")
    _board_args(b)
    b.add_argument("-o", "--output", default="board", help="output path without extension (default: board)")
    b.add_argument("--dpi", type=float, default=600.0, help="resolution of the PNG (default 600)")
    b.add_argument("--page", choices=sorted(cal.PAGES_MM), default="a4", help="PDF paper size (default a4)")
    b.set_defaults(_step=run_board)

    i = sub.add_parser("intrinsics", help="camera matrix and distortion from 10+ images of the board")
    i.add_argument("images", nargs="+", metavar="IMAGE")
    i.add_argument("-o", "--output", required=True, metavar="CAL.yaml", help="calibration file to write (its T_camera_nozzle is kept)")
    _board_args(i)
    i.add_argument("--min-views", type=int, default=10, help="boards found needed (default 10)")
    i.add_argument("--max-rms", type=float, default=1.0, help="refuse above this RMS reprojection error in px (default 1.0)")
    i.add_argument("--k3", action="store_true", help="also fit the k3 distortion term (wide-angle lenses)")
    i.add_argument("--camera-offset", default=None, metavar="DX,DY,DZ",
                   help="rough camera position from the nozzle tip (mm, bed axes) for a new file (default 0,-40,55)")
    i.add_argument("--json", action="store_true", help="print the result as JSON")
    i.set_defaults(_step=run_intrinsics)

    e = sub.add_parser("extrinsics", help="T_camera_nozzle from a printed target: `target`, then `solve`")
    esub = e.add_subparsers(dest="extrinsics_command", metavar="STEP")
    t = esub.add_parser("target", help="G-code of the calibration target and the capture poses")
    t.add_argument("-o", "--output", required=True, metavar="TARGET.gcode")
    t.add_argument("--poses", required=True, metavar="POSES.json", help="where to write the target and capture poses")
    t.add_argument("--bed", default="0,0,250,210", metavar="X0,Y0,X1,Y1", help="bed limits in mm (default 0,0,250,210)")
    t.add_argument("--zmax", type=float, default=200.0, help="Z limit in mm (default 200)")
    t.add_argument("--center", default=None, metavar="X,Y", help="target centre on the bed (default: bed centre)")
    t.add_argument("--nozzle", type=float, default=0.4, help="nozzle diameter in mm (default 0.4)")
    t.add_argument("--grid", default="5x4", metavar="COLSxROWS", help="squares of the target (default 5x4)")
    t.add_argument("--layers", type=int, default=2, help="layers (1..5, default 2)")
    t.add_argument("--layer-height", type=float, default=None, help="mm (default min(0.2, 0.6 x nozzle))")
    t.add_argument("--calibration", metavar="CAL.yaml", help="intrinsics (and a rough T_camera_nozzle) to plan the poses")
    t.add_argument("--camera-offset", default=None, metavar="DX,DY,DZ", help="rough camera position from the nozzle tip (mm); overrides the file's")
    t.add_argument("--tilt", type=float, default=0.0, help="rough camera tilt in degrees with --camera-offset (default 0)")
    t.add_argument("--lifts", default="3,6,9", metavar="MM,...", help="nozzle heights above the target for the poses (default 3,6,9)")
    t.add_argument("--hotend", type=float, default=210.0, help="hotend temperature (default 210)")
    t.add_argument("--bed-temp", type=float, default=60.0, help="bed temperature (default 60)")
    t.add_argument("--filament", type=float, default=1.75, help="filament diameter (default 1.75)")
    t.add_argument("--speed", type=float, default=20.0, help="print speed mm/s (default 20)")
    t.add_argument("--flavor", choices=("klipper", "marlin"), default="klipper", help="how --visit pause is written (default klipper)")
    t.add_argument("--visit", choices=("none", "dwell", "pause"), default="none",
                   help="after printing, visit the poses: wait --dwell s (dwell) or PAUSE/M0 (pause) at each (default none)")
    t.add_argument("--dwell", type=float, default=3.0, help="seconds at each pose with --visit dwell (default 3)")
    t.add_argument("--motors-on", type=float, default=30.0, metavar="MIN",
                   help="after printing, keep the motors on this many minutes (idle timeout; 0: leave the printer's) (default 30)")
    t.add_argument("--start-gcode", metavar="FILE", help="start G-code to use instead of the built-in heat + home")
    t.add_argument("--end-gcode", metavar="FILE", help="G-code appended at the end")
    t.set_defaults(_step=run_target)

    k = esub.add_parser("capture", help="move to each pose (Klipper through Moonraker, or Marlin over serial) and take the photos")
    k.add_argument("--poses", required=True, metavar="POSES.json")
    k.add_argument("--moonraker", metavar="URL", help="Klipper: Moonraker's address, e.g. http://127.0.0.1:7125")
    k.add_argument("--serial", metavar="PORT", help="Marlin: serial port (/dev/ttyACM0) or pyserial URL")
    k.add_argument("--baud", type=int, default=115200, help="Marlin baud rate (default 115200)")
    k.add_argument("--print", dest="print_file", metavar="TARGET.gcode",
                   help="Marlin: print this (the target) over the same connection first (opening the port resets most boards)")
    k.add_argument("--camera", required=True, metavar="SRC", help="http://.../snapshot, webcam:NAME, v4l2:/dev/videoN (docs/cameras.md)")
    k.add_argument("-o", "--output", required=True, metavar="DIR", help="folder for pose01.png, pose02.png, ...")
    k.add_argument("--safe-z", type=float, default=None, help="Z for moves between poses (default: highest pose + 5 mm)")
    k.add_argument("--settle", type=float, default=0.5, help="seconds to wait after each move before the photo (default 0.5)")
    k.add_argument("--feed", type=float, default=6000.0, help="XY feedrate mm/min (default 6000)")
    k.set_defaults(_step=run_capture)

    s = esub.add_parser("solve", help="T_camera_nozzle from images of the printed target taken at the poses")
    s.add_argument("images", nargs="+", metavar="IMAGE", help="one per pose, in pose order")
    s.add_argument("--calibration", required=True, metavar="CAL.yaml", help="the intrinsics (updated with T_camera_nozzle)")
    s.add_argument("--poses", required=True, metavar="POSES.json")
    s.add_argument("-o", "--output", default=None, metavar="OUT.yaml", help="write here instead of updating --calibration")
    s.add_argument("--max-residual", type=float, default=0.5, help="refuse above this RMS residual in mm at the bed (default 0.5)")
    s.add_argument("--min-views", type=int, default=3, help="views that must agree (default 3)")
    s.add_argument("--annotate", metavar="DIR", help="write each view with the solved overlay into DIR")
    s.add_argument("--json", action="store_true")
    s.set_defaults(_step=run_solve)

    c = sub.add_parser("check", help="px/mm and an overlay of a known object on a captured image")
    c.add_argument("image", metavar="IMAGE")
    c.add_argument("--calibration", required=True, metavar="CAL.yaml")
    c.add_argument("--pose", required=True, metavar="X,Y,Z", help="nozzle position when the image was taken")
    g = c.add_mutually_exclusive_group(required=True)
    g.add_argument("--target", metavar="POSES.json", help="overlay the printed calibration target (and measure its offset)")
    g.add_argument("--gcode", metavar="FILE", help="overlay a layer's external perimeters (with --layer)")
    c.add_argument("--layer", type=int, help="layer number for --gcode")
    c.add_argument("-o", "--output", default=None, metavar="OUT.png", help="annotated image (default IMAGE.check.png)")
    c.add_argument("--json", action="store_true")
    c.set_defaults(_step=run_check)
    p.set_defaults(_calibrate_parser=p, _extrinsics_parser=e)


def run(args) -> int:
    step = getattr(args, "_step", None)
    if step is None:
        parser = args._extrinsics_parser if args.calibrate_command == "extrinsics" else args._calibrate_parser
        parser.print_help()
        return 2
    return step(args)


# ---- board -----------------------------------------------------------

def run_board(a) -> int:
    spec = _board_spec(a)
    if not 50 <= a.dpi <= 2400:
        raise ClpError("--dpi must be 50..2400")
    cal.page_size((spec.cols + 2) * spec.square_mm, (spec.rows + 2) * spec.square_mm, a.page)  # refuse before rendering
    px, dpi = cal.board_dpi_square(spec.square_mm, a.dpi)
    img = cal.board_image(spec, px)
    w_mm, h_mm = img.shape[1] * spec.square_mm / px, img.shape[0] * spec.square_mm / px
    caption = (f"clp calibration board: {spec.kind} {spec.cols}x{spec.rows} squares of {spec.square_mm:g} mm"
               + (f", markers {spec.marker_mm:g} mm {spec.dictionary}" if spec.kind == "charuco" else "")
               + ". Print at 100 % (no fit-to-page); measure a square and give its size with --square-mm.")
    pdf = cal.pdf_bytes(img, w_mm, h_mm, a.page, caption)
    out = a.output[:-4] if a.output.lower().endswith((".png", ".pdf")) else a.output
    _write_atomic(out + ".png", cal.png_bytes(img, dpi))
    _write_atomic(out + ".pdf", pdf)
    print(f"wrote {out}.png ({img.shape[1]}x{img.shape[0]} px at {dpi:.2f} dpi) and {out}.pdf ({a.page}, true scale)")
    print(f"board: {spec.kind} {spec.cols}x{spec.rows} squares of {spec.square_mm:g} mm ({w_mm - 2 * spec.square_mm:g} x "
          f"{h_mm - 2 * spec.square_mm:g} mm), {spec.inner[0]}x{spec.inner[1]} inner corners")
    print("print at 100 % scale, glue it flat to something rigid, check a square with calipers")
    return 0


# ---- intrinsics --------------------------------------------------------

def run_intrinsics(a) -> int:
    spec = _board_spec(a)
    images = [(os.path.basename(p), _read_image(p)) for p in a.images]
    existing = None
    if os.path.exists(a.output):
        try:
            existing = CameraModel.from_yaml(a.output)
        except CalibrationError as exc:
            raise ClpError(f"{a.output} exists but is not a calibration file ({exc}); left untouched: choose another -o") from None
    res = cal.calibrate_intrinsics(images, spec, min_views=a.min_views, max_rms=a.max_rms, fix_k3=not a.k3)
    if existing is not None:
        model = CameraModel(res.image_size, res.camera_matrix, res.dist_coeffs, existing.T_camera_nozzle, dict(existing.extra))
        kept = "kept T_camera_nozzle from the existing file"
        if tuple(existing.image_size) != tuple(res.image_size):
            kept += f" (image size changed {existing.image_size[0]}x{existing.image_size[1]} -> {res.image_size[0]}x{res.image_size[1]})"
    else:
        off = _floats(a.camera_offset, 3, "--camera-offset") if a.camera_offset else DEFAULT_OFFSET
        model = CameraModel(res.image_size, res.camera_matrix, res.dist_coeffs, look_down_T_CN(off))
        _meta(model)["extrinsics"] = {"calibrated": False, "note": f"rough guess: camera at {list(off)} mm from the nozzle, looking "
                                      "straight down; run `clp calibrate extrinsics`"}
        kept = "T_camera_nozzle is a rough guess until `clp calibrate extrinsics solve`"
    _meta(model)["intrinsics"] = {"rms_px": round(res.rms_px, 4), "views": len(res.used), "board": f"{spec.kind} {spec.cols}x{spec.rows} "
                                  f"{spec.square_mm:g}mm", "date": _now()}
    model.save(a.output)
    summary = res.summary()
    if a.json:
        print(json.dumps({"output": a.output, **summary}, indent=2))
        return 0
    K = res.camera_matrix
    print(f"intrinsics from {len(res.used)} of {len(res.views)} images: RMS {res.rms_px:.3f} px (bound {a.max_rms} px), "
          f"coverage {res.coverage:.0%}")
    print(f"  fx {K[0, 0]:.2f}  fy {K[1, 1]:.2f}  cx {K[0, 2]:.2f}  cy {K[1, 2]:.2f}  (1-sigma fx {res.std_intrinsics[0]:.2f}, "
          f"cx {res.std_intrinsics[2]:.2f} px)")
    print("  dist k1 k2 p1 p2 k3: " + " ".join(f"{v:.5f}" for v in res.dist_coeffs.ravel()))
    for v in res.views:
        state = f"{v.error_px:.3f} px, tilt {v.tilt_deg:.0f} deg" if v.error_px is not None and not v.reason else v.reason
        print(f"  {v.name:30s} {state}")
    print(f"wrote {a.output}: {kept}")
    return 0


# ---- extrinsics: target ---------------------------------------------------

def _guess_model(a) -> tuple[CameraModel, str]:
    if a.calibration:
        model = CameraModel.from_yaml(a.calibration)
        why = f"intrinsics from {a.calibration}"
    else:
        model = CameraModel.example()
        why = "no --calibration: the example camera (run `clp calibrate intrinsics` first for poses that fit your camera)"
    if a.camera_offset:
        off = _floats(a.camera_offset, 3, "--camera-offset")
        model = CameraModel(model.image_size, model.camera_matrix, model.dist_coeffs, look_down_T_CN(off, a.tilt), model.extra)
        why += f", camera guessed at {list(off)} mm from the nozzle, tilt {a.tilt:g} deg"
    return model, why


def _read_text(path: str | None, what: str) -> str | None:
    if path is None:
        return None
    try:
        with open(path, encoding="utf-8") as fh:
            return fh.read()
    except OSError as exc:
        raise ClpError(f"{what} {path}: {exc.strerror}") from None


def run_target(a) -> int:
    bed = _floats(a.bed, 4, "--bed")
    if bed[2] - bed[0] < 40 or bed[3] - bed[1] < 40:
        raise ClpError("--bed must be X0,Y0,X1,Y1 with at least 40 mm each way")
    center = _floats(a.center, 2, "--center") if a.center else ((bed[0] + bed[2]) / 2, (bed[1] + bed[3]) / 2)
    cols, rows = _grid(a.grid, "--grid")
    kw = {"cols": cols, "rows": rows, "layers": a.layers}
    if a.layer_height:
        kw["layer_height"] = a.layer_height
    spec = cal.TargetSpec.for_nozzle(a.nozzle, center, **kw)
    check_target_on_bed(spec, bed)
    guess, why = _guess_model(a)
    lifts = _floats(a.lifts, len(a.lifts.split(",")), "--lifts")
    poses = cal.capture_poses(spec, guess, bed, lifts, zmax=a.zmax)
    if not 0 <= a.motors_on <= 240:
        raise ClpError("--motors-on must be 0..240 minutes")
    settings = PrintSettings(hotend=a.hotend, bed_temp=a.bed_temp, filament=a.filament, speed=a.speed, flavor=a.flavor,
                                 motors_on_min=a.motors_on,
                                 start_gcode=_read_text(a.start_gcode, "--start-gcode"), end_gcode=_read_text(a.end_gcode, "--end-gcode"))
    gcode = target_gcode(spec, bed, settings, poses, a.visit, a.dwell)
    doc = cal.poses_document(spec, poses, guess)
    _write_atomic(a.output, gcode)
    _write_atomic(a.poses, json.dumps(doc, indent=1) + "\n")
    print(f"wrote {a.output}: {spec.cols}x{spec.rows} squares of {spec.square_mm:g} mm at pitch {spec.pitch_mm:g} mm, "
          f"{spec.layers} layer(s), top at Z{spec.z_top:g}, centred at X{center[0]:g} Y{center[1]:g}")
    print(f"wrote {a.poses}: {len(poses)} capture poses ({why})")
    for k, p in enumerate(poses, 1):
        print(f"  pose {k:2d}: G1 X{p[0]:.2f} Y{p[1]:.2f} Z{p[2]:.2f}")
    return 0


# ---- extrinsics: capture (Klipper through Moonraker, or Marlin) -------------

_MOVE_TIMEOUT = 120.0   # s for one pose move (the port waits for the moves to finish)


@contextlib.asynccontextmanager
async def _printer(a):
    """The host's Printer port and its Z limit: Moonraker's HTTP API (Klipper) or a Marlin link."""
    if bool(a.moonraker) == bool(a.serial):
        raise ClpError("give --moonraker URL (Klipper) or --serial PORT (Marlin), one of them")
    if a.print_file and not a.serial:
        raise ClpError("--print is for Marlin (--serial): on Klipper print the target as any file, then capture")
    if a.moonraker:
        from ..hosts.moonraker.http_printer import MoonrakerHttpPrinter

        async with MoonrakerHttpPrinter(a.moonraker) as printer:
            if "xyz" not in await printer.homed_axes():
                raise ClpError("the printer is not homed: home it (G28) and run again (the print stays where it is; "
                               "see docs/calibration.md if Z homes over the target)")
            yield printer, (await printer.bed_limits()).zmax
        return
    from ..hosts.marlin.plain import gcode_lines, print_lines
    from ..hosts.marlin.printer import MarlinPrinter
    from ..hosts.marlin.protocol import MarlinLink
    from ..ports import BedLimits

    link = await asyncio.to_thread(MarlinLink(a.serial, a.baud).open)
    try:
        if a.print_file:
            lines = gcode_lines(_read_text(a.print_file, "--print"))
            print(f"printing {a.print_file} ({len(lines)} lines) ...")
            sys.stdout.flush()
            await asyncio.to_thread(print_lines, link, lines, "the target")
        zmax = float("inf")   # Marlin does not say; its soft endstops refuse what is out of range
        yield MarlinPrinter(link, bed=BedLimits(zmax=zmax)), zmax
    finally:
        link.close()


def _pose_move(x: float, y: float, z: float, safe: float, feed: float) -> str:
    """Up first, across, then down to the pose (never below it): the print stays untouched."""
    return f"G90\nG1 Z{safe:.3f} F600\nG1 X{x:.3f} Y{y:.3f} F{feed:.0f}\nG1 Z{z:.3f} F600"


async def _tour(a, poses, top: float, safe: float) -> None:
    import time

    import cv2

    from ..cameras import open_camera

    async with _printer(a) as (printer, zmax):
        if safe < top or safe > zmax:
            raise ClpError(f"--safe-z {safe:g} must be above every pose and below the Z limit {zmax:g}")
        cam = open_camera(a.camera, moonraker_url=a.moonraker)
        if cam is None:
            raise ClpError("--camera none cannot take photos")
        os.makedirs(a.output, exist_ok=True)
        try:
            for i, (x, y, z) in enumerate(poses, 1):
                await printer.send(_pose_move(x, y, z, safe, a.feed), _MOVE_TIMEOUT)
                await asyncio.sleep(max(0.0, a.settle))
                frame = await cam.capture(time.monotonic(), None)   # exposed after the head stopped
                path = os.path.join(a.output, f"pose{i:02d}.png")
                ok, buf = cv2.imencode(".png", frame)
                if not ok:
                    raise ClpError(f"cannot encode the frame of pose {i}")
                _write_atomic(path, buf.tobytes())
                print(f"pose {i:2d}/{len(poses)}: X{x:.2f} Y{y:.2f} Z{z:.2f} -> {path}")
                sys.stdout.flush()
        finally:
            await cam.close()
            try:
                await printer.send(f"G90\nG1 Z{safe:.3f} F600", _MOVE_TIMEOUT)
            except ClpError:
                pass


def run_capture(a) -> int:
    spec, poses = _load_poses(a.poses)
    if not poses:
        raise ClpError(f"{a.poses} lists no capture poses")
    top = max(p[2] for p in poses)
    safe = a.safe_z if a.safe_z is not None else top + 5.0
    asyncio.run(_tour(a, poses, top, safe))
    print(f"next: clp calibrate extrinsics solve --calibration CAL.yaml --poses {a.poses} {os.path.join(a.output, 'pose*.png')}")
    return 0


# ---- extrinsics: solve -------------------------------------------------

def _load_poses(path: str):
    text = _read_text(path, "--poses")
    return cal.load_poses_document(text, path)


def run_solve(a) -> int:
    import cv2

    model = CameraModel.from_yaml(a.calibration)
    spec, poses = _load_poses(a.poses)
    if not poses:
        raise ClpError(f"{a.poses} lists no capture poses")
    images = [(os.path.basename(p), _read_image(p)) for p in a.images]
    res = cal.solve_extrinsics(model, spec, poses, images, min_views=a.min_views, max_residual_mm=a.max_residual)
    out = CameraModel(model.image_size, model.camera_matrix, model.dist_coeffs, res.T_camera_nozzle, dict(model.extra))
    meta = _meta(out)
    meta["extrinsics"] = {"calibrated": True, "residual_mm_rms": round(res.residual_mm_rms, 4),
                          "residual_mm_max": round(res.residual_mm_max, 4), "views": len(res.inliers), "date": _now()}
    dest = a.output or a.calibration
    out.save(dest)
    if a.annotate:
        os.makedirs(a.annotate, exist_ok=True)
        for v, (_, img) in zip(res.views, images):
            if img is None:
                continue
            lines = [f"{v.name}: " + (f"residual {v.residual_mm_rms:.3f} mm RMS" if v.residual_mm_rms is not None else v.reason[:60])]
            ann = cal.overlay(img, out, v.pose, spec.outlines(), v.pixels, lines)
            cv2.imwrite(os.path.join(a.annotate, os.path.splitext(v.name)[0] + ".solve.png"), ann)
    summary = res.summary()
    if a.json:
        print(json.dumps({"output": dest, **summary}, indent=2))
        return 0
    cam = summary["camera_in_nozzle_frame_mm"]
    print(f"T_camera_nozzle from {len(res.inliers)} of {len(res.views)} views: camera at X{cam[0]:+.2f} Y{cam[1]:+.2f} Z{cam[2]:+.2f} mm "
          "from the nozzle tip")
    print(f"  residual at the bed: {res.residual_mm_rms:.3f} mm RMS, {res.residual_mm_max:.3f} mm max "
          f"({res.reproj_px_rms:.2f} px RMS); per-view spread {res.spread_mm:.3f} mm, {res.spread_deg:.3f} deg")
    for v in res.views:
        state = f"{v.residual_mm_rms:.3f} mm RMS" if v.inlier else v.reason
        print(f"  {v.name:30s} {state}")
    if res.residual_mm_rms > 0.2:
        print("  note: above 0.2 mm the layer masks will be visibly off: re-run intrinsics or check the target printed flat")
    print(f"wrote {dest}")
    return 0


# ---- check -------------------------------------------------------------

def _layer_outlines(path: str, layer: int | None):
    if layer is None:
        raise ClpError("--gcode needs --layer N")
    from ..gcode.index import index_file

    if not os.path.isfile(path):
        raise ClpError(f"G-code file {path} not found")
    pf = index_file(path)
    lay = pf.layer(layer)
    outlines = [np.column_stack([lp.points, np.full(len(lp.points), lay.z)]) for lp in lay.loops if len(lp.points) >= 2]
    if not outlines:
        raise ClpError(f"layer {layer} of {path} has no external perimeters to overlay")
    return outlines, lay.z


def run_check(a) -> int:
    import cv2

    model = CameraModel.from_yaml(a.calibration)
    pose = _floats(a.pose, 3, "--pose")
    img = _read_image(a.image)
    if img is None:
        raise ClpError(f"{a.image} is not an image OpenCV can read")
    if (img.shape[1], img.shape[0]) != tuple(model.image_size):
        raise ClpError(f"{a.image} is {img.shape[1]}x{img.shape[0]} but {a.calibration} is for "
                       f"{model.image_size[0]}x{model.image_size[1]}: capture in the calibrated mode")
    meta = model.extra.get("calibration") if isinstance(model.extra.get("calibration"), dict) else {}
    report: dict = {"image": a.image, "pose": list(pose)}
    if isinstance(meta.get("extrinsics"), dict) and meta["extrinsics"].get("calibrated") is False:
        report["warning"] = "T_camera_nozzle is a rough guess (extrinsics not calibrated)"
    points = None
    if a.target:
        spec, _ = _load_poses(a.target)
        outlines, z = spec.outlines(), spec.z_top
        m = cal.check_target(img, model, spec, pose)
        if m.get("found"):
            points = m.pop("detected_px")
        report["target"] = m
    else:
        outlines, z = _layer_outlines(a.gcode, a.layer)
    with np.errstate(all="ignore"):
        ppm = model.px_per_mm(pose, z)
    looks_down = (model.T_camera_nozzle[:3, :3].T @ np.array([0.0, 0.0, 1.0]))[2] < -0.2
    if not looks_down or not np.isfinite(ppm) or ppm <= 0:
        raise ClpError(f"by {a.calibration}, the camera does not see the plane Z{z:g} from the nozzle at {a.pose}: "
                       "check --pose, or run `clp calibrate extrinsics`")
    report.update(px_per_mm=round(ppm, 3), plane_z=z)
    lines = [f"{ppm:.2f} px/mm at Z{z:g}, nozzle at {pose[0]:g},{pose[1]:g},{pose[2]:g}"]
    if "target" in report:
        t = report["target"]
        lines.append(f"target offset {t['error_mm_rms']:.3f} mm RMS (max {t['error_mm_max']:.3f})" if t.get("found") else
                     f"target not found: {t['reason'][:70]}")
    if "warning" in report:
        lines.append(report["warning"])
    out = a.output or os.path.splitext(a.image)[0] + ".check.png"
    ann = cal.overlay(img, model, pose, outlines, points, lines)
    ok, buf = cv2.imencode(os.path.splitext(out)[1] or ".png", ann)
    if not ok:
        raise ClpError(f"cannot encode {out}: use a .png or .jpg name")
    _write_atomic(out, buf.tobytes())
    report["annotated"] = out
    if a.json:
        print(json.dumps(report, indent=2))
    else:
        for line in lines:
            print(line)
        print(f"wrote {out}: the green outline should sit on the print")
    return 0
