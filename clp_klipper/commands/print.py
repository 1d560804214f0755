"""`clp print`: print a file on a Marlin-family printer (stock Prusa MK3S) over USB serial,
closed loop after every layer, or as a plain reliable streamer with `--camera none`."""
from __future__ import annotations

import asyncio
import json
import os
import signal
import sys
import time

from ..errors import ClpError

CAPTURE_RETRACT = 1.0  # mm drawn back for the capture pause

NAME = "print"
HELP = "print a G-code file on a Marlin printer over serial (closed loop per layer; --camera none: plain streamer)"


def add_arguments(p):
    p.add_argument("file", metavar="FILE", help="G-code file (Marlin flavour, e.g. PrusaSlicer for the MK3S)")
    p.add_argument("--serial", required=True, metavar="PORT",
                   help="serial port (/dev/ttyACM0, /dev/serial/by-id/...) or pyserial URL (socket://HOST:PORT, rfc2217://HOST:PORT)")
    p.add_argument("--baud", type=int, default=115200, help="baud rate (default: 115200, the MK3S's)")
    p.add_argument("--camera", required=True, metavar="SRC",
                   help="head camera: v4l2:/dev/videoN, http://.../snapshot, files:GLOB, or none (stream only, no inspection)")
    p.add_argument("--calibration", metavar="CAL.yaml", help="camera calibration (needed unless --camera none)")
    p.add_argument("--shadow", action="store_true", help="inspect and record what would be corrected, never correct")
    p.add_argument("--no-correct", action="store_true", help="inspect only: never correct and never pause for defects")
    p.add_argument("--profile", help="policy profile (profiles.yaml), e.g. filaflex60a")
    p.add_argument("--report", metavar="DIR", help="write the report folder here (written at the end, also after a stop)")
    p.add_argument("--no-wipe", action="store_true",
                   help="no Z-shaped wipe tower after each inspection (an unprepared file gets one by default)")
    p.add_argument("--window", type=int, default=1, metavar="N",
                   help="lines in flight (default 1: wait for each ok; up to 4 for Marlin's default buffer)")
    p.add_argument("--ok-timeout", type=float, default=10.0, metavar="S",
                   help="seconds without an ok before the printer is probed (default 10; more than M109's report interval)")
    cam = p.add_argument_group("camera settings (see docs/cameras.md)")
    cam.add_argument("--camera-width", type=int, metavar="PX", help="V4L2 resolution width (default: the device's)")
    cam.add_argument("--camera-height", type=int, metavar="PX", help="V4L2 resolution height (default: the device's)")
    cam.add_argument("--camera-fourcc", default="MJPG", metavar="CODE", help="V4L2 pixel format (default: MJPG)")
    cam.add_argument("--camera-exposure", type=float, metavar="V", help="fixed exposure, device units (default: auto)")
    cam.add_argument("--camera-focus", type=float, metavar="V", help="fixed absolute focus (default: the device's)")
    cam.add_argument("--camera-white-balance", type=float, metavar="K", help="fixed white balance, Kelvin")
    cam.add_argument("--camera-flush-frames", type=int, default=4, metavar="N", help="frames dropped before each V4L2 capture (default: 4, 0-30)")
    cam.add_argument("--camera-timeout", type=float, default=5.0, metavar="S", help="seconds per capture (default: 5, 0.5-60)")
    cam.add_argument("--light-on-gcode", default="", metavar="GCODE", help="G-code before each capture, e.g. 'M42 P8 S255' (default: none)")
    cam.add_argument("--light-off-gcode", default="", metavar="GCODE", help="G-code after each capture (default: none)")
    cam.add_argument("--light-settle", type=float, default=0.0, metavar="S", help="seconds between light on and the frame (default: 0, 0-10)")
    p.add_argument("--bed", metavar="X,Y,Z", default=None,
                   help="build volume in mm (default: the file's bed_shape, else 250,210,210 for the MK3S)")


def _bed(args, pf):
    from ..control.ports import BedLimits

    if args.bed:
        try:
            x, y, z = (float(v) for v in args.bed.split(","))
        except ValueError:
            raise ClpError(f"--bed {args.bed!r}: expected X,Y,Z in mm, e.g. 250,210,210") from None
        return BedLimits(0.0, 0.0, x, y, z)
    if pf is not None and pf.bed:
        x0, y0, x1, y1 = pf.bed
        return BedLimits(x0, y0, x1, y1, 210.0)
    return BedLimits()


def run(args) -> int:
    from ..cameras import parse_source
    from ..errors import GcodeError

    if not os.path.isfile(args.file):
        raise GcodeError("no such file", path=args.file)
    if not 1 <= args.window <= 64:
        raise ClpError("--window must be between 1 and 64 (4 for Marlin's default command buffer)")
    if args.ok_timeout <= 0:
        raise ClpError("--ok-timeout must be positive")
    from ..hosts.marlin.host import _check_plain_text

    _check_plain_text(args.file)
    src = parse_source(args.camera)
    if src.kind != "none" and not args.calibration:
        raise ClpError("--calibration CAL.yaml is needed for a camera (or use --camera none to stream only)")
    try:
        return asyncio.run(_main(args, src))
    except KeyboardInterrupt:
        print("clp print: interrupted", file=sys.stderr)
        return 130


class _Console:
    """The live progress line on stderr (one line per layer when not a terminal)."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self._last_layer = -1
        self._width = 0

    def progress(self, p) -> None:
        text = p.line()
        if self.tty:
            pad = max(0, self._width - len(text))
            self.stream.write("\r" + text + " " * pad)
            self._width = len(text)
        elif p.layer != self._last_layer or p.state != "printing":
            self.stream.write(text + "\n")
        self._last_layer = p.layer
        self.stream.flush()

    def say(self, text: str) -> None:
        if self.tty and self._width:
            self.stream.write("\n")
            self._width = 0
        self.stream.write(text + "\n")
        self.stream.flush()


async def _ask(console: _Console, prompt: str) -> str:
    console.say("")
    try:
        return await asyncio.to_thread(input, prompt)
    except (EOFError, OSError):
        return "s"      # nobody to answer: stop (the safe choice)


async def _main(args, src) -> int:
    from ..gcode.index import index_file
    from ..hosts.marlin.host import Streamer, index_segments
    from ..hosts.marlin.printer import MarlinPrinter
    from ..hosts.marlin.protocol import MarlinLink

    console = _Console()
    try:
        pf = await asyncio.to_thread(index_file, args.file)
        segments = index_segments(pf)
    except ClpError:
        raise
    except Exception as exc:
        if src.kind != "none":
            raise ClpError(f"cannot index {args.file} for the closed loop ({type(exc).__name__}: {exc}); "
                           "--camera none streams it without the layer index") from None
        # a plain streamer needs no layer model: cut the file at its layer markers instead
        from ..hosts.marlin.host import scan_segments

        console.say(f"clp print: layer index unavailable ({type(exc).__name__}: {exc}); streaming by layer markers")
        pf, segments = None, await asyncio.to_thread(scan_segments, args.file)
    bed = _bed(args, pf)

    controller = camera = None
    if src.kind != "none":
        controller = _controller_parts(args, src)

    def on_message(kind: str, text: str) -> None:
        if kind in ("error", "fatal", "warning"):
            console.say(f"clp print: {text}")

    link = MarlinLink(args.serial, args.baud, window=args.window, ok_timeout=args.ok_timeout, on_message=on_message)
    console.say(f"clp print: connecting to {args.serial} at {args.baud} baud ...")
    await asyncio.to_thread(link.open)
    t0 = time.monotonic()
    wipe = None
    if controller is not None and pf is not None and not pf.prepared and not args.no_wipe:
        from ..gcode.wipe import plan_wipe
        try:
            wipe = plan_wipe(pf, bed=bed)
        except ClpError as exc:
            console.say(f"clp print: no wipe tower ({exc}); the nozzle is not re-primed after captures")
    streamer = Streamer(link, args.file, segments, bed=bed, wipe=wipe, pf=pf)
    printer = MarlinPrinter(link, bed=bed, modal=streamer.modal, on_notify=lambda m: console.say(f"clp: {m}"),
                            on_hand_to_user=streamer.request_user_pause)
    ctl = None
    if controller is not None:
        try:
            ctl, camera = controller(pf, printer)
        except BaseException:
            await asyncio.to_thread(link.close)
            raise

        async def on_layer(seg):
            from ..control.ports import LayerContext

            # Retract for the capture pause (the wipe that follows re-primes); balanced after it.
            restore = "M83" if not streamer.modal.abs_e else "M82"
            await printer.send(f"M83\nG1 E-{CAPTURE_RETRACT:g} F2100\n{restore}", timeout=60)
            try:
                return await ctl.handle_layer(LayerContext(seg.layer, seg.z or 0.0, seg.bbox))
            finally:
                restore = "M83" if not streamer.modal.abs_e else "M82"
                await printer.send(f"M83\nG1 E{CAPTURE_RETRACT:g} F2100\n{restore}", timeout=60)

        streamer.on_layer = on_layer
    loop = asyncio.get_running_loop()
    try:
        loop.add_signal_handler(signal.SIGINT, streamer.interrupt)
    except (NotImplementedError, RuntimeError):
        pass
    if pf is not None:
        console.say(f"clp print: {pf.line_count} lines, {len(pf.layers)} layers, estimated {pf.total_time_s / 60:.0f} min"
                    + ("" if ctl else " (no camera: streaming only)"))
    try:
        outcome = await streamer.run(ask=lambda q: _ask(console, q), on_progress=console.progress)
    finally:
        try:
            loop.remove_signal_handler(signal.SIGINT)
        except (NotImplementedError, RuntimeError):
            pass
        report = None
        if ctl is not None:
            try:
                report = await ctl.finish()
            except Exception as exc:
                console.say(f"clp print: report not written: {exc}")
        if camera is not None:
            try:
                await camera.close()
            except Exception:
                pass
        _write_stream_report(args, streamer, link, time.monotonic() - t0, report)
        await asyncio.to_thread(link.close)
    console.say(f"clp print: {streamer.message}" + (f"; report in {args.report}" if args.report else ""))
    return 0 if outcome == "complete" else 1


def _controller_parts(args, src):
    """A factory for the controller (made once the printer port exists) and the camera."""
    from ..cameras import CameraSettings, open_camera
    from ..control.policy import Policy
    from ..vision.camera import CameraModel

    try:
        from ..control.controller import Controller
    except ImportError as exc:  # pragma: no cover - the controller ships with the package
        raise ClpError(f"the closed loop is not available in this install ({exc}); use --camera none to stream only") from None
    calibration = CameraModel.from_yaml(args.calibration)
    over = {}
    if args.shadow or args.no_correct:
        over["shadow"] = True
    if args.no_correct:
        over["escalation"] = "continue"
    policy = Policy.from_profile(args.profile, over) if args.profile else Policy.from_dict(over)
    if not 0 <= args.camera_flush_frames <= 30:
        raise ClpError("--camera-flush-frames must be between 0 and 30")
    if not 0.5 <= args.camera_timeout <= 60:
        raise ClpError("--camera-timeout must be between 0.5 and 60 s")
    if not 0 <= args.light_settle <= 10:
        raise ClpError("--light-settle must be between 0 and 10 s")
    settings = CameraSettings(width=args.camera_width, height=args.camera_height, fourcc=args.camera_fourcc,
                              exposure=args.camera_exposure, focus=args.camera_focus,
                              white_balance=args.camera_white_balance, flush_frames=args.camera_flush_frames,
                              timeout_s=args.camera_timeout)

    def make(pf, printer):
        camera = cam = open_camera(src, settings)    # once the printer answers: nothing to close on a bad port
        if args.light_on_gcode or args.light_off_gcode:
            from ..cameras.light import LitCamera

            cam = LitCamera(camera, printer, args.light_on_gcode, args.light_off_gcode, args.light_settle)
        ctl = Controller(pf, printer, cam, calibration, policy, report_dir=args.report,
                         source_name=os.path.basename(args.file), settings_extra={"host": "marlin", "serial": args.serial})
        return ctl, cam

    return make


def _write_stream_report(args, streamer, link, elapsed: float, report) -> None:
    """stream.json beside the controller's report: what the link did (also for --camera none)."""
    if not args.report:
        return
    os.makedirs(args.report, exist_ok=True)
    data = {
        "file": os.path.abspath(args.file), "serial": args.serial, "baud": args.baud, "window": args.window,
        "outcome": streamer.outcome, "message": streamer.message, "elapsed_s": round(elapsed, 2),
        "layers_sent": streamer.progress.layer, "layers": streamer.progress.layers,
        "lines_sent": streamer.progress.lines, "percent": round(streamer.progress.percent, 2),
        "link": vars(link.stats), "firmware_errors": link.errors[-50:], "temperatures": link.temps,
        "skipped_klipper_commands": streamer.skipped[:20], "closed_loop": report is not None,
    }
    path = os.path.join(args.report, "stream.json")
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2)
    os.replace(tmp, path)
