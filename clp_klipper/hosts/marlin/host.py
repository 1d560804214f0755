"""The Marlin streamer: a file, layer by layer, over a MarlinLink.

The file is cut into segments that cover it exactly (the start G-code, then each
layer from its first line to the next layer's first line, then the end G-code).
Each segment is read from disk while it is sent, so memory stays flat however big
the file is. After a layer's segment has been acknowledged, the per-layer hook
(the controller) runs with the print waiting at that point; then the next layer
goes. The layer cuts come from the layer index (`clp_klipper.gcode.index`) when it
is available, else from a one-pass marker scan (`;LAYER_CHANGE`, `;LAYER:` ...).
"""
from __future__ import annotations

import asyncio
import dataclasses
import math
import os
import re
import time
from dataclasses import dataclass, field
from typing import Awaitable, Callable, Iterator

from ...control.ports import BedLimits
from ...errors import GcodeError, PrinterError
from ...gcode.machine import PRUSA, Flavour, Machine
from .protocol import MarlinLink, clean

_LAYER_MARKERS = (b";LAYER_CHANGE", b";LAYER:", b"; CHANGE_LAYER", b"; layer ")
_Z_RE = re.compile(rb"^;\s*Z(?:_HEIGHT)?:\s*(-?[\d.]+)")
_GZ_RE = re.compile(rb"^G[01]\b[^;]*?\bZ\s*(-?[\d.]+)")
# Klipper-only commands a `clp prepare`d or Klipper-flavoured file may hold: Marlin would refuse them
_KLIPPER_ONLY = re.compile(r"^(CAPTURE_LAYER|WIPE_Z|CLP_[A-Z_]+|EXCLUDE_OBJECT\w*|SET_PRINT_STATS_INFO|SET_\w+|PRINT_START|PRINT_END)\b", re.I)


@dataclass
class Segment:
    layer: int | None        # 1-based layer index; None for the start / end G-code
    byte_start: int
    byte_end: int
    z: float | None = None
    time_s: float = 0.0
    bbox: tuple | None = None


def _params(cmd: str) -> dict[str, str]:
    """KEY=VALUE words of an extended command (WIPE_Z LAYER=3 Z=0.6 ...)."""
    out = {}
    for word in cmd.split()[1:]:
        k, sep, v = word.partition("=")
        if sep:
            out[k.upper()] = v
    return out


def check_plain_text(path: str) -> None:
    """Refuse what would stream as garbage: compressed or binary G-code."""
    with open(path, "rb") as f:
        head = f.read(4)
    if head[:2] == b"\x1f\x8b":
        raise GcodeError("is gzip-compressed: decompress it first (gunzip -k FILE) and print the .gcode", path=path)
    if head == b"GCDE":
        raise GcodeError("is binary G-code (.bgcode): export plain G-code from the slicer (binary G-code off)", path=path)


def scan_segments(path: str) -> list[Segment]:
    """One pass over the file: segments at layer markers (PrusaSlicer, Orca, Cura, Bambu, S3D)."""
    starts: list[tuple[int, float | None]] = []
    pos = 0
    pending = False
    with open(path, "rb") as f:
        for line in f:
            s = line.lstrip()
            if s.startswith(_LAYER_MARKERS):
                starts.append((pos, None))
                pending = True
            elif pending:
                m = _Z_RE.match(s) or _GZ_RE.match(s)
                if m:
                    try:
                        starts[-1] = (starts[-1][0], float(m.group(1)))
                    except ValueError:
                        pass
                    pending = False
            pos += len(line)
    size = pos
    if not starts:
        return [Segment(None, 0, size)]
    segs = [Segment(None, 0, starts[0][0])] if starts[0][0] > 0 else []
    for i, (b, z) in enumerate(starts):
        end = starts[i + 1][0] if i + 1 < len(starts) else size
        segs.append(Segment(i + 1, b, end, z))
    return segs


def index_segments(pf) -> list[Segment]:
    """Segments from the layer index: each layer plus the gap before it; the rest is start/end G-code."""
    size = len(pf.data)
    segs: list[Segment] = []
    pos = 0
    for lay in pf.layers:
        if not segs and lay.byte_start > 0:
            segs.append(Segment(None, 0, lay.byte_start))
            pos = lay.byte_start
        segs.append(Segment(lay.index, pos, lay.byte_end, lay.z, lay.time_s, lay.bbox))
        pos = lay.byte_end
    if pos < size:
        segs.append(Segment(None, pos, size))
    return segs or [Segment(None, 0, size)]


def load_segments(path: str):
    """(segments, PrintFile or None): the layer index when it is there, else the marker scan."""
    try:
        from ...gcode.index import index_file  # the layer model (helper module; may not exist yet)
    except ImportError:
        return scan_segments(path), None
    pf = index_file(path)
    return index_segments(pf), pf


# ---------------------------------------------------------------- modal state
@dataclass
class Modal(Machine):
    """What the stream has set so far: what a pause must restore.

    The motion and modes are `gcode.machine.Machine` in Prusa-Firmware's flavour (the MK3S
    firmware: G90/G91 leave E alone, E follows M82/M83); the rest is what only a pause needs
    (temperatures, M486 objects)."""

    flavour: Flavour = PRUSA
    hotend: float | None = None
    bed: float | None = None
    objects: dict[int, str] = field(default_factory=dict)
    cancelled: set[int] = field(default_factory=set)
    current_object: int | None = None

    def __copy__(self) -> Modal:
        c = dataclasses.replace(self)
        c.shift = list(self.shift)
        return c

    def feed(self, cmd: str) -> None:
        c0 = cmd[:1]
        if c0 not in "GMgm":
            return
        step = self.apply(cmd)
        if step is None:
            return
        head, up = step.command, step.line.code.upper()
        if head in ("M104", "M109", "M140", "M190"):
            m = re.search(r"[SR]\s*(-?\d*\.?\d+)", up)
            if m:
                if head in ("M104", "M109"):
                    self.hotend = float(m.group(1))
                else:
                    self.bed = float(m.group(1))
        elif head == "M106" and self.fan is not None:
            self.fan = int(self.fan)
        elif head == "M486":
            rest = step.line.code[4:]
            m = re.search(r"S\s*(-?\d+)", up)
            if m:
                s = int(m.group(1))
                self.current_object = s if s >= 0 else None
                a = re.search(r'A\s*"?([^"]*)"?', rest)
                if s >= 0:
                    self.objects.setdefault(s, a.group(1).strip() if a and a.group(1).strip() else f"object{s}")
            m = re.search(r"P\s*(\d+)", up)
            if m:
                self.cancelled.add(int(m.group(1)))
            if re.search(r"\bC\b", up) and self.current_object is not None:
                self.cancelled.add(self.current_object)

    def restore_modes(self) -> list[str]:
        # G90/G91 first: on Marlin 2 they also set E, so the E mode must come after them
        out = ["G90" if self.abs_xyz else "G91", "M83" if self.m83 else "M82"]
        if self.f:
            out.append(f"G1 F{self.f:g}")
        return out


# ---------------------------------------------------------------- safe sequences
@dataclass
class SafeMoves:
    retract: float = 1.0       # mm of filament drawn back while parked
    lift: float = 10.0         # mm of Z lift (less near the top of the build volume)
    park_x: float | None = None  # default: the bed's front-left corner + 10 mm
    park_y: float | None = None
    travel_f: float = 6000.0
    z_f: float = 600.0
    retract_f: float = 2100.0


def _lift(m: Modal, bed: BedLimits, want: float) -> float:
    z = m.z or 0.0
    return max(0.0, min(want, bed.zmax - z - 1.0))


def pause_gcode(m: Modal, bed: BedLimits, s: SafeMoves) -> list[str]:
    """Park: retract, lift, move aside; heaters stay on."""
    px = s.park_x if s.park_x is not None else bed.xmin + 10.0
    py = s.park_y if s.park_y is not None else bed.ymin + 10.0
    # M83 as well as G91: on Prusa-Firmware G91 leaves E alone, and an M82 file's "E-1" would
    # be an absolute move of the whole filament back to -1 mm
    out = ["M400", "G91", "M83", f"G1 E-{s.retract:g} F{s.retract_f:g}"]
    lift = _lift(m, bed, s.lift)
    if lift > 0:
        out.append(f"G1 Z{lift:.3f} F{s.z_f:g}")
    out += ["G90", f"G1 X{px:.3f} Y{py:.3f} F{s.travel_f:g}", "M400"]
    out += m.restore_modes()
    return out


def resume_gcode(m: Modal, bed: BedLimits, s: SafeMoves) -> list[str]:
    """Back to where the print stopped (XY at the lifted height, then Z down to it), un-retract, modes back."""
    out = ["G90"]
    if m.x is not None and m.y is not None:
        out.append(f"G1 X{m.x:.3f} Y{m.y:.3f} F{s.travel_f:g}")
    if m.z is not None:
        out.append(f"G1 Z{m.z:.3f} F{s.z_f:g}")
    out += ["G91", "M83", f"G1 E{s.retract:g} F{s.retract_f:g}", "M400"]
    out += m.restore_modes()
    return out


def stop_gcode(m: Modal, bed: BedLimits, s: SafeMoves) -> list[str]:
    """Stop: retract, lift, heaters off, fan off, motors off."""
    out = ["G91", "M83", f"G1 E-{max(s.retract, 2.0):g} F{s.retract_f:g}"]
    lift = _lift(m, bed, s.lift)
    if lift > 0:
        out.append(f"G1 Z{lift:.3f} F{s.z_f:g}")
    out += ["G90", "M104 S0", "M140 S0", "M107", "M400", "M84"]
    return out


RESET_OFF = ["M104 S0", "M140 S0", "M107", "M84"]


def restore_gcode(saved: Modal, bed: BedLimits, s: SafeMoves, lift: float = 1.0, unretract: float = 0.0) -> list[str]:
    """Back to the file's own state after a layer turn the printer's owner cut short (the
    Klipper hold's RESTORE_GCODE_STATE MOVE=1): lift, over the file's XY, down to its Z,
    `unretract` mm of filament back (the capture retraction), then its G90/G91, M82/M83, E
    coordinate (after the un-retraction, so the file's next E is what it expects) and feedrate."""
    out = ["G90"]
    if saved.z is not None:
        dz = max(0.0, min(lift, bed.zmax - saved.z - 1.0))
        out += ["G91", f"G1 Z{dz:.3f} F{s.z_f:g}", "G90"] if dz > 0 else []
    if saved.x is not None and saved.y is not None:
        out.append(f"G1 X{saved.x:.3f} Y{saved.y:.3f} F{s.travel_f:g}")
    if saved.z is not None:
        out.append(f"G1 Z{saved.z:.3f} F{s.z_f:g}")
    if unretract:
        out += ["M83", f"G1 E{unretract:g} F{s.retract_f:g}"]
    out.append("M83" if saved.m83 else "M82")
    if saved.abs_e:
        out.append(f"G92 E{saved.e:.5f}")
    if not saved.abs_xyz:
        out.append("G91")
    if saved.f:
        out.append(f"G1 F{saved.f:g}")
    return out


# ---------------------------------------------------------------- streamer
@dataclass
class Progress:
    layer: int = 0
    layers: int = 0
    bytes_done: int = 0
    bytes_total: int = 0
    lines: int = 0
    eta_s: float | None = None
    defects_last: int | None = None
    corrections: int = 0
    state: str = "printing"
    note: str = ""            # what the printer itself is doing (paused on its panel, filament change)
    started: float = field(default_factory=time.monotonic)

    @property
    def percent(self) -> float:
        return 100.0 * self.bytes_done / self.bytes_total if self.bytes_total else 100.0

    def line(self) -> str:
        eta = "--:--" if self.eta_s is None else _hms(self.eta_s)
        d = "-" if self.defects_last is None else str(self.defects_last)
        note = f"  {self.note}" if self.note else ""
        return (f"layer {self.layer}/{self.layers}  {self.percent:5.1f}%  ETA {eta}  "
                f"defects(last) {d}  corrections {self.corrections}  [{self.state}]{note}")


def _hms(s: float) -> str:
    s = max(0, int(round(s)))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


LayerHook = Callable[[Segment], Awaitable[object]]


class Streamer:
    """Streams a file over a link; `on_layer(segment)` runs after each layer (the closed loop)."""

    def __init__(self, link: MarlinLink, path: str, segments: list[Segment] | None = None, *,
                 on_layer: LayerHook | None = None, bed: BedLimits | None = None, moves: SafeMoves | None = None,
                 job_timeout: float | None = None, wipe=None, pf=None, keepalive_s: float | None = 5.0,
                 say: Callable[[str], None] | None = None):
        self.link = link
        self.path = os.fspath(path)
        if not os.path.isfile(self.path):
            raise GcodeError("no such file", path=self.path)
        check_plain_text(self.path)
        self.segments = segments if segments is not None else load_segments(self.path)[0]
        self.on_layer = on_layer
        self.bed = bed or BedLimits()
        self.moves = moves or SafeMoves()
        self.modal = Modal()
        self.skipped: list[str] = []
        # The Z-shaped wipe after each layer's inspection: from the file's own WIPE_Z lines when
        # it was `clp prepare`d, else from `wipe` (a gcode.wipe.WipePlan) and the layer model `pf`.
        self.wipe = wipe
        self.pf = pf
        self._wipe_params: dict | None = None
        self.wipes = 0
        self.progress = Progress(layers=sum(1 for s in self.segments if s.layer is not None),
                                 bytes_total=self.segments[-1].byte_end if self.segments else 0)
        self._times = [s.time_s for s in self.segments]
        self._have_times = any(self._times)
        self._interrupt: asyncio.Event | None = None
        self._user_pause: str | None = None
        self.outcome: str = "not started"     # complete | paused | stopped | cancelled | error
        self.message: str = ""
        self._t0 = time.monotonic()
        # the printer's own controls (its LCD menu, M600, recoverable stops): see _on_event
        self.say = say or (lambda text: None)
        self.keepalive_s = keepalive_s        # the MK3S offers Pause/Stop for a USB print only while
        self.keepalives = 0                   # a G command came in the last 10 s: G4 P0 while we hold
        self._ka_job = None
        self.owner_events: list[dict] = []    # what the printer said and did, for stream.json
        self._pause_request: str | None = None
        self.in_turn = False                  # the per-layer hook (the controller) is at work
        self.on_turn_stop: Callable[[str, bool], None] | None = None   # e.g. Controller.stop_layer
        self.on_owner: list[Callable[[str, str], None]] = []          # told when the printer takes over
        self._discard: dict[int, str] = {}
        self._on_progress = None
        self._pause_asked_at = 0.0
        self.reactions: dict[str, list[float]] = {}   # event -> seconds from its line to our reaction
        link.on_event = self._on_event

    # ---- lines -------------------------------------------------------------
    def _lines(self, seg: Segment) -> Iterator[str]:
        """The segment's lines, read from disk as they are sent; the modal state follows."""
        with open(self.path, "rb") as f:
            f.seek(seg.byte_start)
            left = seg.byte_end - seg.byte_start
            while left > 0:
                raw = f.readline(left)
                if not raw:
                    break
                left -= len(raw)
                self.progress.bytes_done += len(raw)
                cmd = clean(raw.decode("utf-8", "replace"))
                if not cmd:
                    continue
                if cmd[:6].upper() == "WIPE_Z":
                    # printed after the inspection, not in the middle of the layer's hold
                    self._wipe_params = _params(cmd)
                    continue
                if cmd[0] not in "GMTgmt" and _KLIPPER_ONLY.match(cmd):
                    if len(self.skipped) < 100:
                        self.skipped.append(cmd)
                    continue
                self.modal.feed(cmd)
                self.progress.lines += 1
                yield cmd

    # ---- the printer's own controls ------------------------------------------------
    def _on_event(self, kind: str, text: str) -> None:
        """From the link's reader thread: the printer's owner (or the firmware) acted."""
        now = time.monotonic()
        layer = self.progress.layer
        self.owner_events.append({"t_s": round(now - self._t0, 3), "kind": kind, "text": text, "layer": layer})
        if kind == "pause":
            if self.link.held is None and self._pause_request is None:
                self._pause_request = text
                self._pause_asked_at = now
                self.say("clp print: pause asked on the printer: pausing at the next safe point (M601)")
                if self.in_turn and self.on_turn_stop:
                    self.on_turn_stop("pause asked on the printer", False)
        elif kind in ("paused", "supervision"):
            self._pause_request = None
            if self.in_turn and self.on_turn_stop:
                self.on_turn_stop("paused on the printer", False)
            for cb in self.on_owner:
                cb(kind, text)
            self._react(kind, now)
            self.say("clp print: " + ("paused on the printer: nothing is sent until it is resumed there"
                                      if kind == "paused" else
                                      f"the printer stopped ({text}): waiting; recover it from its panel"))
        elif kind in ("resume", "resumed"):
            self._pause_request = None          # a pause asked for and taken back before its safe point
            self.say("clp print: resumed on the printer")
        elif kind == "user_wait":
            why = "the printer waits for its user (filament change)"
            if self.in_turn and self.on_turn_stop:
                self.on_turn_stop(why, True)
            elif layer:
                self._discard.setdefault(layer, why)
            self.say(f"clp print: {text.split('busy:', 1)[-1].strip()} on the printer (layer {layer}): waiting; "
                     "this layer's inspection is discarded")
        elif kind == "user_done":
            self.say("clp print: the printer goes on")
        elif kind == "cancel":
            self._react(kind, now)
            self.say(f"clp print: {self.link.cancelled or 'cancelled on the printer'}: nothing more is sent")
        elif kind == "check":
            self.say(f"clp print: printer check {text}")
        else:
            self.say(f"clp print: printer says {text}")

    def _react(self, kind: str, t_line: float) -> None:
        self.reactions.setdefault(kind, []).append(time.monotonic() - t_line)

    def discard_reason(self, layer: int) -> str | None:
        """Why this layer's inspection does not count (a filament change during it), or None."""
        if self.link.user_wait_since is not None:
            return "the printer waits for its user (filament change)"
        return self._discard.get(layer)

    @property
    def owner_has_it(self) -> bool:
        """The printer's owner paused or cancelled: nothing of ours may move."""
        return self.link.held is not None or self.link.cancelled is not None

    def _note(self) -> str:
        link = self.link
        if link.cancelled:
            return "[cancelled on the printer]"
        if link.held:
            return f"[{link.held}]"
        if link.user_wait_since is not None:
            return f"[the printer waits for you (filament change?) {time.monotonic() - link.user_wait_since:.0f} s]"
        if self._pause_request:
            return "[pause asked on the printer: at the next safe point]"
        return ""

    async def _owner_safe_point(self) -> None:
        """A pause asked on the printer's panel: here nothing of ours is half done: M601."""
        if self._pause_request is None or self.link.held is not None or self.link.fatal:
            return
        self._pause_request = None
        self.link.pause_stream(True)
        job = self.link.submit(["M601"], name="pause asked on the printer")
        self._react("pause", self._pause_asked_at)
        try:
            await asyncio.to_thread(self.link.wait_job, job, 60.0)
        finally:
            self.link.pause_stream(False)
        if self.link.held is None and not self.link.fatal:
            # no `paused` notice: this firmware does not pause itself on M601: park here and ask
            self.request_user_pause("the printer asked to pause and did not pause itself on M601")

    async def _monitor(self) -> None:
        """The 10 s rule while we hold the print, and the progress line while the printer waits."""
        last_note = None
        tick = 0.1 if self.keepalive_s is None else min(0.1, self.keepalive_s / 5)
        while True:
            await asyncio.sleep(tick)
            note = self._note()
            self.progress.note = note
            if note != last_note and self._on_progress:
                last_note = note
                self._on_progress(self.progress)
            if self.keepalive_s is None or not (self.in_turn or self.progress.state == "paused"):
                continue
            link = self.link
            if (link.held or link.cancelled or link.fatal or link.user_wait_since is not None
                    or time.monotonic() - link.last_write < self.keepalive_s - 2 * tick   # gaps stay <= keepalive_s
                    or (self._ka_job is not None and not self._ka_job.done.is_set()) or not link.drained()):
                continue
            self._ka_job = link.submit(["G4 P0"], name="keepalive")
            self.keepalives += 1

    # ---- running -------------------------------------------------------------
    def interrupt(self) -> None:
        """Ctrl-C: stop taking new lines; the print loop then asks pause or stop."""
        self.link.pause_stream(True)
        if self._interrupt is not None:
            self._interrupt.set()

    def request_user_pause(self, reason: str) -> None:
        """Escalation from the controller: after this layer, park and let the user decide."""
        self._user_pause = reason
        self.interrupt()

    async def run(self, ask: Callable[[str], Awaitable[str]] | None = None,
                  on_progress: Callable[[Progress], None] | None = None) -> str:
        """Stream the whole file. Returns the outcome: complete | stopped | error."""
        self._interrupt = asyncio.Event()
        self._t0 = time.monotonic()
        self._on_progress = on_progress
        monitor = asyncio.create_task(self._monitor())
        try:
            for i, seg in enumerate(self.segments):
                if seg.layer is not None:
                    self.progress.layer = seg.layer
                self._eta(i)
                if not await self._stream(seg, ask, on_progress):
                    return self.outcome
                if seg.layer is not None and self.on_layer is not None and not self.owner_has_it:
                    self.progress.state = "inspecting"
                    self.in_turn = True
                    try:
                        rec = await self.on_layer(seg)
                    finally:
                        self.in_turn = False
                    self._account(rec)
                    self.progress.state = "printing"
                    if self._interrupt.is_set() and not await self._interrupted(ask):
                        return self.outcome
                if self.link.fatal:
                    raise self.link.fatal
                await self._owner_safe_point()
                if seg.layer is not None:
                    await self._wipe_after(seg)
            self.outcome, self.message = "complete", "print complete"
            self.progress.state = "complete"
            return self.outcome
        except PrinterError as exc:
            await self._on_failure(exc)
            return self.outcome
        finally:
            monitor.cancel()
            self.progress.note = self._note()
            if on_progress:
                on_progress(self.progress)

    def _account(self, rec) -> None:
        if rec is None:
            return
        d = getattr(rec, "defects_before", None)
        if d is not None:
            self.progress.defects_last = d
        if getattr(rec, "corrected", False):
            self.progress.corrections += 1

    def _eta(self, i: int) -> None:
        if self._have_times:
            self.progress.eta_s = sum(self._times[i:])
        else:
            done, total = self.progress.bytes_done, self.progress.bytes_total
            el = time.monotonic() - self._t0
            self.progress.eta_s = el * (total - done) / done if done > 0 and el > 1 else None

    async def _stream(self, seg: Segment, ask, on_progress) -> bool:
        job = self.link.submit(self._lines(seg), name=f"layer {seg.layer}" if seg.layer else "start/end G-code",
                               pausable=True)
        last = 0.0
        while not job.done.is_set():
            await asyncio.sleep(0.02)
            if self._pause_request is not None:
                await self._owner_safe_point()
            if self._interrupt.is_set():
                if not await self._interrupted(ask):
                    self.link.abort_jobs("print stopped by the user")
                    return False
            now = time.monotonic()
            if on_progress and now - last > 0.5:
                last = now
                if not self._have_times:
                    self._eta(0)
                on_progress(self.progress)
        if job.error:
            raise job.error
        return True

    async def _drain(self, timeout: float = 600.0) -> None:
        """Wait for the lines in flight (the stream is paused) to be acknowledged."""
        end = time.monotonic() + timeout
        while not self.link.fatal:
            if self.link.drained():
                return
            if self.link.waiting_for_user():
                end = max(end, time.monotonic() + 1.0)
            if time.monotonic() > end:
                raise PrinterError("the printer did not finish its queued moves")
            await asyncio.sleep(0.01)
        raise self.link.fatal

    def wipe_start(self, seg: Segment) -> tuple[float, float] | None:
        """Where this layer's wipe stroke starts when that is its capture pose (a START corner:
        the file's WIPE_Z, read while the layer streamed, or the planned wipe); else None."""
        from ...gcode.wipe import params_start

        if self._wipe_params is not None:
            return params_start(self._wipe_params)
        if self.wipe is not None and self.wipe.at_capture and seg.layer is not None:
            return self.wipe.start_xy(seg.layer)
        return None

    def _wipe_gcode(self, seg: Segment) -> str | None:
        from ...gcode.wipe import wipe_stroke_from_params, wipe_stroke_gcode

        params, self._wipe_params = self._wipe_params, None
        if params is not None:
            return wipe_stroke_from_params(params)
        if self.wipe is None or self.pf is None or not (1 <= seg.layer <= len(self.pf.layers)):
            return None
        lay = self.pf.layers[seg.layer - 1]
        return wipe_stroke_gcode(self.wipe, lay.index, lay.z, lay.height, lay.end_state)

    async def _wipe_after(self, seg: Segment) -> None:
        """One stroke of the wipe tower: re-primes the nozzle after the capture pause."""
        text = self._wipe_gcode(seg)
        if not text:
            return
        lines = [c for c in (clean(l) for l in text.splitlines()) if c]
        for c in lines:
            self.modal.feed(c)
        await self.send_lines(lines)
        self.wipes += 1

    async def send_lines(self, lines: list[str], timeout: float = 300.0) -> None:
        """Lines of the host's own (park, resume, restore, wipe), sent and waited for."""
        job = self.link.submit(lines, name="host commands")
        await asyncio.to_thread(self.link.wait_job, job, timeout)

    async def _interrupted(self, ask) -> bool:
        """Ask pause or stop and do it. True: go on printing; False: stopped."""
        self._interrupt.clear()
        if self.owner_has_it:
            # paused on the printer's panel: nothing of ours may move; leave it to the printer
            self.link.abort_jobs("print stopped by the user")
            self.progress.state = "stopped"
            self.outcome = "stopped"
            self.message = ("stopped by the user while the printer held the print: nothing was sent; "
                            "the printer stays paused with its heaters on: stop it from its panel")
            return False
        await self._drain()
        reason, self._user_pause = self._user_pause, None
        if reason:
            answer = "p"
        else:
            answer = (await ask("pause or stop? [p/s] ")) if ask else "s"
        if answer.strip().lower().startswith("p"):
            await self.pause()
            why = f" ({reason})" if reason else ""
            answer = (await ask(f"paused{why}, heaters on. resume or stop? [r/s] ")) if ask else "s"
            if answer.strip().lower().startswith("r"):
                await self.resume()
                return True
        await self.stop("stopped by the user")
        return False

    async def pause(self) -> None:
        """Park (retract, lift, move aside), heaters on. The file's job stays queued, paused."""
        self.progress.state = "paused"
        await self.send_lines(pause_gcode(self.modal, self.bed, self.moves))
        self.outcome, self.message = "paused", "paused by the user"

    async def resume(self) -> None:
        await self.send_lines(resume_gcode(self.modal, self.bed, self.moves))
        self.progress.state = "printing"
        self.link.pause_stream(False)

    async def stop(self, why: str) -> None:
        """Retract, lift, heaters off, motors off; the rest of the file is dropped."""
        self.progress.state = "stopped"
        self.link.abort_jobs(why)
        self.link.pause_stream(False)
        await self.send_lines(stop_gcode(self.modal, self.bed, self.moves))
        self.outcome, self.message = "stopped", why

    async def _on_failure(self, exc: PrinterError) -> None:
        self.outcome, self.message = "error", str(exc)
        self.progress.state = "error"
        kind = getattr(exc, "kind", None)
        if kind == "cancelled" or self.link.cancelled:
            # Stop on the printer's panel: it aborted, cooled down and freed the motors already
            self.outcome, self.progress.state = "cancelled", "cancelled"
            self.message = f"{self.link.cancelled or exc} (layer {self.progress.layer}); nothing more was sent"
            return
        if kind not in ("reset", "host"):
            return      # halted, silent or disconnected: nothing can be sent
        # reset: the firmware rebooted, heaters are off already: keep them off, free the motors.
        # host: the firmware is fine but this host cannot go on: stop safely.
        lines = RESET_OFF if kind == "reset" else stop_gcode(self.modal, self.bed, self.moves)
        try:
            await asyncio.to_thread(self.link.recover, 5.0)
            await self.send_lines(lines, timeout=60.0)
        except Exception as err:
            self.message += f" (the safe stop failed too: {err}; turn the heaters off at the printer)"
