"""`clp print`: print a file on a Marlin-family printer (stock Prusa MK3S) over USB serial,
closed loop after every layer, or as a plain reliable streamer with `--camera none`."""
from __future__ import annotations

import asyncio
import os
import sys

from ..errors import ClpError

NAME = "print"
HELP = "print a G-code file on a Marlin printer over serial (closed loop per layer; --camera none: plain streamer)"


def add_arguments(p) -> None:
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


def run(args) -> int:
    from ..cameras import parse_source
    from ..errors import GcodeError

    if not os.path.isfile(args.file):
        raise GcodeError("no such file", path=args.file)
    if not 1 <= args.window <= 64:
        raise ClpError("--window must be between 1 and 64 (4 for Marlin's default command buffer)")
    if args.ok_timeout <= 0:
        raise ClpError("--ok-timeout must be positive")
    from ..hosts.marlin.host import check_plain_text

    check_plain_text(args.file)
    src = parse_source(args.camera)
    if src.kind != "none" and not args.calibration:
        raise ClpError("--calibration CAL.yaml is needed for a camera (or use --camera none to stream only)")
    from ..hosts.marlin.session import run_print

    try:
        return asyncio.run(run_print(args, src))
    except KeyboardInterrupt:
        print("clp print: interrupted", file=sys.stderr)
        return 130
