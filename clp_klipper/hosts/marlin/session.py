"""`clp print` as a whole: the link, the streamer, the printer port, the controller and the
camera put together, run, and the reports written. The command only parses its arguments
and calls `run_print(args)`; `args` carries the options of `clp print` (see
commands/print.py for their names and meaning).

The layer turn (`LayerTurn`): after a layer's lines were acknowledged, retract 1 mm, the
controller's capture / detect / ironing, 1 mm back. When the printer's owner takes the print
over during the turn (paused on its panel, a recoverable stop), nothing of ours is sent until
the printer gives it back; then the file's position, modes and E come back (as the Klipper
hold's RESTORE_GCODE_STATE) and the retraction is balanced. A filament change during the
layer discards that layer's inspection.
"""
from __future__ import annotations

import asyncio
import copy
import json
import os
import signal
import sys
import time

from ...errors import ClpError

CAPTURE_RETRACT = 1.0  # mm drawn back for the capture pause


class Console:
    """The live progress line on stderr (one line per layer when not a terminal)."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self._last_layer = -1
        self._last_note = ""
        self._width = 0

    def progress(self, p) -> None:
        text = p.line()
        if self.tty:
            pad = max(0, self._width - len(text))
            self.stream.write("\r" + text + " " * pad)
            self._width = len(text)
        elif p.layer != self._last_layer or p.state != "printing" or p.note != self._last_note:
            self.stream.write(text + "\n")
        self._last_layer = p.layer
        self._last_note = p.note
        self.stream.flush()

    def say(self, text: str) -> None:
        if self.tty and self._width:
            self.stream.write("\n")
            self._width = 0
        self.stream.write(text + "\n")
        self.stream.flush()


async def ask(console: Console, prompt: str) -> str:
    console.say("")
    try:
        return await asyncio.to_thread(input, prompt)
    except (EOFError, OSError):
        return "s"      # nobody to answer: stop (the safe choice)


def bed_of(args, pf):
    from ...control.ports import BedLimits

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


class LayerTurn:
    """The per-layer hook of the streamer: the capture retraction around the controller's turn,
    the owner's take-over handled (see the module's docstring)."""

    def __init__(self, streamer, printer, ctl):
        self.streamer, self.printer, self.ctl = streamer, printer, ctl
        streamer.on_turn_stop = ctl.stop_layer
        streamer.on_owner.append(printer.owner_took_over)

    def _e_mode(self) -> str:
        return "M83" if not self.streamer.modal.abs_e else "M82"

    async def __call__(self, seg):
        from ...control.ports import LayerContext
        from ...errors import PrinterError
        from .host import restore_gcode
        from .printer import QueuedBehindUserWait

        st, printer = self.streamer, self.printer
        saved = copy.copy(st.modal)
        printer.cut = False
        why = st.discard_reason(seg.layer)
        if why:
            self.ctl.stop_layer(why, discard=True)
        retracted = False
        rec = None
        try:
            # Retract for the capture pause (the wipe that follows re-primes); balanced after it.
            try:
                await printer.send(f"M83\nG1 E-{CAPTURE_RETRACT:g} F2100\n{self._e_mode()}", timeout=60)
            except QueuedBehindUserWait:     # queued behind a filament change: it runs, so does its balance
                self.ctl.stop_layer("the printer waits for its user (filament change)", discard=True)
            except PrinterError:
                retracted = printer.cut and printer.sent_of_last() >= 2   # its G1 E- was written before the hold
                raise
            retracted = True
            start = st.wipe_start(seg)      # the capture waits over the wipe's start, the wipe goes on from there
            extra = {"wipe_start": start} if start is not None else {}
            rec = await self.ctl.handle_layer(LayerContext(seg.layer, seg.z or 0.0, seg.bbox, extra=extra))
        except PrinterError:
            pass            # the owner took over before the turn began, or the link failed: said elsewhere
        if printer.cut and not st.link.fatal:
            # the printer's owner cut the turn short: once the printer gives the print back,
            # the file's own state comes back, then the retraction is balanced
            await self._until_released()
            if st.link.fatal:
                return rec
            lines = restore_gcode(saved, st.bed, st.moves, unretract=CAPTURE_RETRACT if retracted else 0.0)
            for c in lines:
                st.modal.feed(c)
            await st.send_lines(lines)
            return rec
        if retracted:
            feed = f"\nG1 F{saved.f:g}" if saved.f else ""     # the file's feedrate, not the retraction's
            try:
                await printer.send(f"M83\nG1 E{CAPTURE_RETRACT:g} F2100\n{self._e_mode()}{feed}", timeout=60)
            except QueuedBehindUserWait:
                pass        # queued in order: it runs once the user is done (the streamer waits for it)
            except PrinterError:
                if not printer.cut:
                    raise
                done = printer.sent_of_last() >= 2          # its G1 E was written before the hold
                await self._until_released()
                if not st.link.fatal:
                    lines = ([] if done else ["M83", f"G1 E{CAPTURE_RETRACT:g} F2100"]) + [self._e_mode()]
                    await st.send_lines(lines + ([feed.strip()] if feed else []))
        return rec

    async def _until_released(self) -> None:
        link = self.streamer.link
        while link.held is not None and not link.fatal:
            await asyncio.sleep(0.02)


async def run_print(args, src) -> int:
    """The whole print (see the module's docstring); returns the exit code."""
    from ...gcode.index import index_file
    from .host import Streamer, index_segments
    from .printer import MarlinPrinter
    from .protocol import MarlinLink

    console = Console()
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
        from .host import scan_segments

        console.say(f"clp print: layer index unavailable ({type(exc).__name__}: {exc}); streaming by layer markers")
        pf, segments = None, await asyncio.to_thread(scan_segments, args.file)
    bed = bed_of(args, pf)

    controller = camera = None
    if src.kind != "none":
        controller = controller_parts(args, src)

    def on_message(kind: str, text: str) -> None:
        if kind in ("error", "fatal", "warning"):
            console.say(f"clp print: {text}")

    link = MarlinLink(args.serial, args.baud, window=args.window, ok_timeout=args.ok_timeout, on_message=on_message)
    console.say(f"clp print: connecting to {args.serial} at {args.baud} baud ...")
    await asyncio.to_thread(link.open)
    t0 = time.monotonic()
    wipe = None
    if controller is not None and pf is not None and not pf.prepared and not args.no_wipe:
        from ...gcode.wipe import plan_wipe
        try:
            wipe = plan_wipe(pf, bed=bed, camera=controller.calibration, lift=controller.policy.lift_mm)
            console.say(f"clp print: {wipe.placement()}")
        except ClpError as exc:
            console.say(f"clp print: no wipe tower ({exc}); the nozzle is not re-primed after captures")
    streamer = Streamer(link, args.file, segments, bed=bed, wipe=wipe, pf=pf, say=console.say,
                        keepalive_s=getattr(args, "keepalive", 5.0))
    printer = MarlinPrinter(link, bed=bed, modal=streamer.modal, on_notify=lambda m: console.say(f"clp: {m}"),
                            on_hand_to_user=streamer.request_user_pause)
    ctl = None
    if controller is not None:
        try:
            ctl, camera = controller(pf, printer)
        except BaseException:
            await asyncio.to_thread(link.close)
            raise
        streamer.on_layer = LayerTurn(streamer, printer, ctl)
    loop = asyncio.get_running_loop()
    try:
        loop.add_signal_handler(signal.SIGINT, streamer.interrupt)
    except (NotImplementedError, RuntimeError):
        pass
    if pf is not None:
        console.say(f"clp print: {pf.line_count} lines, {len(pf.layers)} layers, estimated {pf.total_time_s / 60:.0f} min"
                    + ("" if ctl else " (no camera: streaming only)"))
    try:
        outcome = await streamer.run(ask=lambda q: ask(console, q), on_progress=console.progress)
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
        write_stream_report(args, streamer, link, time.monotonic() - t0, report)
        await asyncio.to_thread(link.close)
    console.say(f"clp print: {streamer.message}" + (f"; report in {args.report}" if args.report else ""))
    return 0 if outcome == "complete" else 1


def controller_parts(args, src):
    """A factory for the controller (made once the printer port exists) and the camera."""
    from ...cameras import CameraSettings, open_camera
    from ...control.policy import Policy
    from ...vision.camera import CameraModel

    try:
        from ...control.controller import Controller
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
            from ...cameras.light import LitCamera

            cam = LitCamera(camera, printer, args.light_on_gcode, args.light_off_gcode, args.light_settle)
        ctl = Controller(pf, printer, cam, calibration, policy, report_dir=args.report,
                         source_name=os.path.basename(args.file), settings_extra={"host": "marlin", "serial": args.serial})
        return ctl, cam

    make.calibration, make.policy = calibration, policy   # the wipe is placed for this camera and lift
    return make


def write_stream_report(args, streamer, link, elapsed: float, report) -> None:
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
        "printer_events": streamer.owner_events[-100:], "keepalives": streamer.keepalives,
    }
    path = os.path.join(args.report, "stream.json")
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2)
    os.replace(tmp, path)
