"""Marlin's host protocol over pyserial: numbered, checksummed lines, `ok` flow
control, resends, busy/wait, temperatures, errors, kills and resets.

Every command goes out as ``N<n> <cmd>*<checksum>``. The firmware accepts a
numbered line only when n is its last line + 1 and the checksum matches; else it
says ``Error:...`` and ``Resend: <last+1>`` (Prusa-Firmware and Marlin 1.x add
``ok``; Marlin 2 does not). Because the firmware enforces the numbering, a host
that always resends *from the asked line* can neither skip nor duplicate a line;
what is left to get right is the flow control, so that nothing hangs:

* ``window`` lines may be unacknowledged at once (1 = ``ok`` ping-pong; Marlin's
  default command buffer holds 4).
* On a resend request, or when no ``ok`` came for ``ok_timeout`` seconds, the
  link *resyncs*: it stops sending, sends an unnumbered ``M105`` probe and
  ignores every ``ok`` / ``Resend`` until the probe's ``ok T:`` reply. Replies
  come in order, so by then every line sent before is accounted for (accepted or
  dropped); sending resumes from the line the firmware last asked for (or the
  oldest unacknowledged one). M105 lines in a file are not sent: their only
  effect is a temperature report, and an ``ok T:`` must stay the probe's.
* ``echo:busy: processing`` (and temperature lines during M109/M190) re-arm the
  timeout; ``wait`` while lines are in flight starts a resync at once.
* ``start`` (the firmware rebooted), ``!!`` and kill/halt errors are fatal: the
  link stops and every waiter gets a PrinterError saying what happened.

The printer's own controls (Prusa-Firmware's LCD menu during a USB print):

* host action commands ``// action:<name>`` (Prusa-Firmware 3.10-3.13, with a
  space) or ``//action:<name>`` (newer Prusa, Marlin 2 with HOST_ACTION_COMMANDS)
  go to ``on_event``. ``paused`` (and a recoverable stop, ``... Supervision
  required.``) *hold* the link at once: no numbered line is written, no probe,
  no timeout, until ``resume`` / ``resumed``; a ``Resend:`` meanwhile (the
  printer restoring its queue) is kept and served at the release, from the
  history, which covers every line since (the host's own included). ``cancel``
  ends the link: nothing more is written, not even a probe.
* ``busy: paused for user`` (M600, a prompt) marks a user wait: the firmware is
  alive; waiters that would time out keep waiting (see `waiting_for_user`).
"""
from __future__ import annotations

import collections
import logging
import os
import re
import select
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator

from ...errors import PrinterError

log = logging.getLogger(__name__)

MAX_LINE = 95            # Marlin/Prusa MAX_CMD_SIZE is 96 bytes including the terminator
PROBE = "M105"           # the resync probe (unnumbered; its reply is the only `ok T:`)
_TEMP_RE = re.compile(r"(?:^|\s)(T\d*|B|C|P|A|E\d*):\s*(-?\d+(?:\.\d*)?)(?:\s*/\s*(-?\d+(?:\.\d*)?))?")
_POS_RE = re.compile(r"^X:\s*(-?[\d.]+)\s+Y:\s*(-?[\d.]+)\s+Z:\s*(-?[\d.]+)(?:\s+E:\s*(-?[\d.]+))?")
_WAITS = ("M109", "M190", "M116", "G28", "G29", "G80")   # firmware prints temperatures/progress meanwhile
_INT_RE = re.compile(r"-?\d+")
_FATAL_WORDS = ("kill", "halted", "stopped", "m999", "runaway", "maxtemp", "mintemp", "heating failed")
_LINE_ERRORS = ("checksum", "line number", "no line number", "last line")
_ACTION_RE = re.compile(r"^//\s*action:\s*([A-Za-z_]+)\s*(.*)$")
_USER_WAIT = ("paused for user", "paused for input")
_CHECKS = ("M862", "M115 U", "M115 V")     # PrusaSlicer's start checks: the firmware's answer is shown


# ---------------------------------------------------------------- pure helpers
def checksum(text: str | bytes) -> int:
    """Marlin's checksum: XOR of every byte before the '*'."""
    cs = 0
    for c in text.encode("ascii", "replace") if isinstance(text, str) else text:
        cs ^= c
    return cs


def format_line(n: int, cmd: str) -> bytes:
    """``N<n> <cmd>*<cs>\\n``; PrinterError when the firmware could not hold the line."""
    body = f"N{n} {cmd}"
    out = f"{body}*{checksum(body)}"
    if len(out) > MAX_LINE:
        raise PrinterError(f"G-code line too long for Marlin ({len(out)} > {MAX_LINE} bytes with N and checksum): {cmd[:60]!r}...; shorten it (e.g. the M117 text)")
    return (out + "\n").encode("ascii", "replace")


def clean(raw: str) -> str:
    """The command part of a file line: comment and surrounding blanks removed."""
    i = raw.find(";")
    if i >= 0:
        raw = raw[:i]
    return raw.strip()


def parse_temps(text: str) -> dict[str, tuple[float, float | None]]:
    """``ok T:210.0 /210.0 B:60.0 /60.0 @:0`` -> {'T': (210.0, 210.0), 'B': (60.0, 60.0)}."""
    out: dict[str, tuple[float, float | None]] = {}
    for name, cur, target in _TEMP_RE.findall(text):
        if name.startswith("E") and not target:   # `E:0` in M109 progress is the tool index
            continue
        out[name] = (float(cur), float(target) if target else None)
    return out


def parse_position(text: str) -> tuple[float, float, float, float | None] | None:
    """An M114 reply ``X:10.00 Y:20.00 Z:0.30 E:1.20 Count ...``."""
    m = _POS_RE.match(text.strip())
    if not m:
        return None
    return float(m[1]), float(m[2]), float(m[3]), float(m[4]) if m[4] is not None else None


@dataclass
class Reply:
    kind: str          # ok resend busy wait temp lineerror error fatal supervision action start echo other
    text: str
    line: int | None = None
    temps: dict = field(default_factory=dict)
    action: str = ""   # `// action:pause` -> "pause"
    arg: str = ""      # what follows the action's name (prompt text, notification)
    user: bool = False  # busy: paused for user / input


def parse_reply(text: str) -> Reply:
    t = text.strip()
    low = t.lower()
    if low.startswith("ok"):
        return Reply("ok", t, temps=parse_temps(t) if "T:" in t else {})
    if low.startswith("resend") or low.startswith("rs ") or low.startswith("rs:"):
        m = _INT_RE.search(t.replace("N:", " ").replace("N", " "))
        return Reply("resend", t, line=int(m.group()) if m else None)
    m = _ACTION_RE.match(t)
    if m:
        return Reply("action", t, action=m.group(1).lower(), arg=m.group(2).strip())
    if "busy:" in low:
        return Reply("busy", t, user=any(w in low for w in _USER_WAIT))
    if "supervision required" in low:
        # Prusa-Firmware's recoverable stop (a thermal fault it can pause for): the owner
        # recovers it from the LCD; not the end of the print
        return Reply("supervision", t)
    if low == "wait":
        return Reply("wait", t)
    if t.startswith("!!"):
        return Reply("fatal", t)
    if low.startswith("error"):
        if any(w in low for w in _FATAL_WORDS):
            return Reply("fatal", t)
        if any(w in low for w in _LINE_ERRORS):
            return Reply("lineerror", t)
        return Reply("error", t)
    if low == "start":
        return Reply("start", t)
    if "T:" in t and (temps := parse_temps(t)):
        return Reply("temp", t, temps=temps)
    if low.startswith("echo:"):
        return Reply("echo", t)
    return Reply("other", t)


def _sendable(cmd: str, m110: bool = False) -> bool:
    """Whether the link sends this (cleaned) command: not blank, not `@`, not M105 (the link's
    probe), not M110 (the link's numbering) unless asked for."""
    if not cmd or cmd.startswith("@"):
        return False
    word = cmd.split(None, 1)[0].upper()
    return word != "M105" and (word != "M110" or m110)


# ---------------------------------------------------------------- the link
class Job:
    """A run of G-code lines sent in order; done when every line was acknowledged."""

    def __init__(self, lines: Iterable[str], name: str = "", pausable: bool = False, m110: bool = False):
        # a list is known in full: the job knows when its last line is out (it can finish while
        # the printer holds the print); a stream (the file) finds its end when read
        self.total: int | None = None
        if isinstance(lines, (list, tuple)):
            lines = [c for c in lines if _sendable(clean(c), m110)]
            self.total = len(lines)
        self.it: Iterator[str] = iter(lines)
        self.name = name
        self.pausable = pausable   # pause_stream holds it (the file); host commands are never held
        self.sent = 0          # numbered lines taken from this job
        self.acked = 0
        self.exhausted = False
        self.done = threading.Event()
        self.error: Exception | None = None
        self.first_n: int | None = None
        self.last_n: int | None = None

    def wait(self, timeout: float | None = None) -> None:
        if not self.done.wait(timeout):
            raise PrinterError(f"printer did not finish {self.name or 'the commands'} within {timeout:.0f} s")
        if self.error:
            raise self.error


@dataclass
class _Entry:
    n: int
    data: bytes
    cmd: str
    job: Job | None
    acked: bool = False


@dataclass
class LinkStats:
    lines: int = 0          # distinct numbered lines sent
    resent: int = 0         # lines sent again after a resend request or timeout
    resyncs: int = 0
    resend_requests: int = 0
    timeouts: int = 0
    probes: int = 0
    line_errors: int = 0
    busy: int = 0
    stray_oks: int = 0
    skipped_m105: int = 0
    holds: int = 0          # times the printer took the print over (paused, supervision)
    user_waits: int = 0     # busy: paused for user episodes (M600, prompts)
    actions: int = 0        # host action commands received


class MarlinLink:
    """One serial connection to a Marlin-family firmware, with a reader thread.

    `port` is a device path (/dev/ttyACM0) or a pyserial URL (socket://host:port,
    rfc2217://host:port). Lines are sent from the reader thread the moment an `ok`
    frees a slot, so a one-in-flight link costs one firmware round trip per line.
    """

    def __init__(self, port: str, baud: int = 115200, *, window: int = 1, ok_timeout: float = 10.0,
                 connect_timeout: float = 10.0, history: int = 2048, max_resyncs_per_line: int = 12,
                 max_probes: int = 6, on_message: Callable[[str, str], None] | None = None,
                 on_event: Callable[[str, str], None] | None = None):
        if window < 1:
            raise PrinterError("--window must be at least 1")
        if ok_timeout <= 0:
            raise PrinterError("--ok-timeout must be positive")
        self.port, self.baud, self.window = port, baud, window
        self.ok_timeout, self.connect_timeout = ok_timeout, connect_timeout
        self.max_resyncs_per_line, self.max_probes = max_resyncs_per_line, max_probes
        self.on_message = on_message or (lambda kind, text: None)
        # the printer's own controls: on_event(kind, text) from the reader thread (lock held; keep it short).
        # kind: pause paused resume resumed cancel action supervision user_wait user_done check
        self.on_event = on_event or (lambda kind, text: None)
        self.events: list[tuple[float, str, str]] = []   # (time.monotonic() the line arrived, kind, text)
        self.held: str | None = None       # why the printer holds the print (nothing numbered is written)
        self.cancelled: str | None = None  # the printer cancelled the print (nothing at all is written)
        self.user_wait_since: float | None = None   # busy: paused for user seen, no ok since
        self.last_write = time.monotonic()          # last numbered line written (the 10 s rule)
        self.last_error: str | None = None
        self.fatal_at: float | None = None
        self._probe_due = False            # a resync began while held: its probe goes at the release
        self.stats = LinkStats()
        self.temps: dict[str, tuple[float, float | None]] = {}
        self.position: tuple[float, float, float, float | None] | None = None
        self.errors: list[str] = []        # firmware Error: lines with context
        self.fatal: PrinterError | None = None
        self.firmware: str = ""
        self._ser = None
        self._fd: int | None = None
        self._lock = threading.RLock()
        self._history: collections.deque[_Entry] = collections.deque(maxlen=max(history, 4 * window + 16))
        self._in_flight: collections.deque[_Entry] = collections.deque()
        self._replay: collections.deque[_Entry] = collections.deque()
        self._jobs: collections.deque[Job] = collections.deque()
        self._next_n = 1
        self._resync = False
        self._resync_target: int | None = None
        self._resync_since = 0.0
        self._probes_out = 0          # probe replies still to come
        self._resync_probes = 0       # probes sent in the running resync
        self._resync_count: dict[int, int] = {}
        self._last_progress = time.monotonic()
        self._rxbuf = b""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._online = threading.Event()
        self._paused = False          # stop taking new lines from jobs (in-flight ones finish)
        self.sent_log: list[tuple[str, str]] | None = None   # set to a list to record (job name, command) of every new line

    # ---- open / close ------------------------------------------------------
    def open(self) -> "MarlinLink":
        import serial  # pyserial >= 3.4

        kw = {"baudrate": self.baud, "timeout": 0.05}
        if "://" not in self.port:      # rfc2217:// has no write timeout (NotImplementedError)
            kw["write_timeout"] = max(self.ok_timeout, 5.0)
        try:
            self._ser = serial.serial_for_url(self.port, **kw)
        except (serial.SerialException, OSError, ValueError, NotImplementedError) as exc:
            raise PrinterError(f"cannot open {self.port}: {exc}; check the port (ls /dev/serial/by-id/) and that no other program (OctoPrint, Pronterface) has it open") from None
        fd = getattr(self._ser, "fd", None)
        # posix serial ports and ptys: read whatever is there in one os.read
        self._fd = fd if isinstance(fd, int) and type(self._ser).__module__.endswith("serialposix") else None
        self._thread = threading.Thread(target=self._reader, name="marlin-reader", daemon=True)
        self._thread.start()
        try:
            self._handshake()
        except BaseException:
            self.close()
            raise
        return self

    def _handshake(self) -> None:
        deadline = time.monotonic() + self.connect_timeout
        while not self._online.is_set():
            if self.fatal:
                raise self.fatal
            if time.monotonic() > deadline:
                raise PrinterError(f"no answer from the printer on {self.port} within {self.connect_timeout:.0f} s: check the cable, the port and the baud rate (--baud; a MK3S uses 115200)")
            with self._lock:
                self._probes_out += 1    # its `ok T:` is swallowed like a probe reply
            self._write(b"\n" + PROBE.encode() + b"\n")
            self._online.wait(min(1.0, self.ok_timeout))
        # replies to hello probes the booting firmware did answer arrive now; lost ones never will
        end = time.monotonic() + min(0.5, self.ok_timeout)
        while self._probes_out > 0 and time.monotonic() < end:
            time.sleep(0.005)
        with self._lock:
            self._probes_out = 0
        self.run(["M110 N0"], timeout=self.ok_timeout * 3, name="line-number reset", _raw_m110=True)

    def close(self) -> None:
        self._stop.set()
        if self._thread and self._thread is not threading.current_thread():
            self._thread.join(timeout=2)
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:
                pass
        self._fail(PrinterError("the serial link was closed"), quiet=True, kind="closed")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- sending -----------------------------------------------------------
    def submit(self, lines: Iterable[str], name: str = "", _raw_m110: bool = False, pausable: bool = False) -> Job:
        job = Job(lines, name, pausable, m110=_raw_m110)
        job._m110 = _raw_m110  # type: ignore[attr-defined]
        with self._lock:
            if self.fatal:
                job.error = self.fatal
                job.done.set()
                return job
            if job.total == 0:
                job.done.set()
                return job
            self._jobs.append(job)
            self._pump()
        return job

    def run(self, lines: Iterable[str], timeout: float | None = None, name: str = "", _raw_m110: bool = False) -> Job:
        job = self.submit(lines, name, _raw_m110)
        job.wait(timeout)
        return job

    def pause_stream(self, paused: bool = True) -> None:
        """Stop (or restart) taking new lines from pausable jobs (the file); lines in flight
        finish, and host commands submitted meanwhile still run."""
        with self._lock:
            self._paused = paused
            if not paused:
                self._pump()

    def abort_jobs(self, reason: str) -> None:
        """Drop what is queued (lines not yet sent); waiters get PrinterError(reason)."""
        with self._lock:
            err = PrinterError(reason)
            for job in self._jobs:
                job.error = err
                job.done.set()
            self._jobs.clear()
            self._replay = collections.deque(e for e in self._replay if e.job is None)

    def drop_job(self, job: Job, reason: str) -> None:
        """Send no more of `job` (its unsent lines are dropped; lines already sent stay in the
        history, so a resend the firmware asks for is still served). Its waiter gets PrinterError."""
        with self._lock:
            if job in self._jobs:
                self._jobs.remove(job)
            if not job.done.is_set():
                job.error = PrinterError(reason)
                job.done.set()

    def drained(self) -> bool:
        """Nothing in flight, nothing to resend, no resync running."""
        with self._lock:
            return not self._in_flight and not self._replay and not self._resync

    def idle(self) -> bool:
        with self._lock:
            return not self._in_flight and not self._replay and not self._jobs and not self._resync

    def _write(self, data: bytes) -> None:
        if self.cancelled:
            return
        try:
            if self._fd is not None:
                view = memoryview(data)
                while view:
                    try:
                        k = os.write(self._fd, view)
                    except BlockingIOError:
                        select.select([], [self._fd], [], 1.0)
                        continue
                    view = view[k:]
            else:
                self._ser.write(data)
        except Exception as exc:
            self._fail(PrinterError(f"cannot write to {self.port}: {exc} (printer disconnected?)"), kind="link")

    def _next_entry(self) -> _Entry | None:
        if self._replay:
            return self._replay.popleft()
        for job in list(self._jobs):
            if self._paused and job.pausable:
                continue              # a paused file: host commands queued behind it may go
            if not job.exhausted:
                e = self._take(job)
                if e is not None:
                    return e
                job.exhausted = True
            if job.acked >= job.sent:
                self._finish_job(job)
                continue
            return None               # its last lines are in flight: the next job waits (order)
        return None

    def _take(self, job: Job) -> _Entry | None:
        try:
            return self._take_from(job)
        except PrinterError:
            raise
        except Exception as exc:   # the job's source (a file being read) failed
            raise PrinterError(f"cannot read {job.name or 'the commands'}: {type(exc).__name__}: {exc}; the print is stopped") from None

    def _take_from(self, job: Job) -> _Entry | None:
        for raw in job.it:
            cmd = clean(raw)
            if not cmd or cmd.startswith("@"):
                continue
            word = cmd.split(None, 1)[0].upper()
            if word == "M105":
                self.stats.skipped_m105 += 1
                continue
            if word == "M110" and not getattr(job, "_m110", False):
                continue   # the link owns the numbering
            n = self._next_n
            if word == "M110":
                cmd = f"M110 N{n}"
            e = _Entry(n, format_line(n, cmd), cmd, job)
            self._next_n += 1
            job.sent += 1
            if job.first_n is None:
                job.first_n = n
            job.last_n = n
            if job.total is not None and job.sent >= job.total:
                job.exhausted = True
            self._history.append(e)
            self.stats.lines += 1
            if self.sent_log is not None:
                self.sent_log.append((job.name, cmd))
            return e
        return None

    def _finish_job(self, job: Job) -> None:
        try:
            self._jobs.remove(job)
        except ValueError:
            pass
        job.done.set()

    def _pump(self) -> None:
        """Send while the window has room (called with the lock held)."""
        try:
            while (not self._resync and self.fatal is None and self.held is None
                   and len(self._in_flight) < self.window):
                e = self._next_entry()
                if e is None:
                    break
                if not self._in_flight:
                    self._last_progress = time.monotonic()
                self._in_flight.append(e)
                self.last_write = time.monotonic()
                self._write(e.data)
        except PrinterError as exc:
            self._fail(exc)

    # ---- receiving ---------------------------------------------------------
    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                if self._fd is not None:
                    r, _, _ = select.select([self._fd], [], [], 0.05)
                    data = os.read(self._fd, 65536) if r else b""
                    if r and not data:
                        raise OSError("end of file")
                else:
                    data = self._ser.read(self._ser.in_waiting or 1)
            except Exception as exc:
                if not self._stop.is_set():
                    self._fail(PrinterError(f"lost the serial link {self.port}: {exc} (printer unplugged or powered off?)"), kind="link")
                return
            try:
                if data:
                    self._rxbuf += data
                    while True:
                        i = self._rxbuf.find(b"\n")
                        if i < 0:
                            break
                        line, self._rxbuf = self._rxbuf[:i], self._rxbuf[i + 1:]
                        text = line.decode("ascii", "replace").strip()
                        if text:
                            with self._lock:
                                self._on_line(text)
                with self._lock:
                    self._check_timeout()
            except Exception as exc:   # a bug here must stop the print, never leave it waiting
                log.exception("serial host failure")
                self._fail(PrinterError(f"internal error in the serial host ({type(exc).__name__}: {exc}); the print is stopped"))
                return

    def _on_line(self, text: str) -> None:
        r = parse_reply(text)
        if r.temps:
            self.temps.update(r.temps)
        kind = r.kind
        if self.cancelled:
            return                          # the print is over: nothing is answered any more
        if kind == "ok" and self.user_wait_since is not None:
            self.user_wait_since = None
            self._event("user_done", text)
        if kind in ("echo", "other", "error") and self._in_flight and self._in_flight[0].cmd.upper().startswith(_CHECKS):
            self._event("check", f"{self._in_flight[0].cmd}: {text}")
        if kind == "ok":
            self._online.set()
            if r.temps and (self._probes_out > 0 or self._resync):
                # a probe reply; the first one of a resync settles it (later ones are swallowed here)
                self._probes_out = max(0, self._probes_out - 1)
                if self._resync:
                    self._end_resync()
                return
            if self._resync:
                return                      # an ok of a line sent before the resync
            self._ack()
        elif kind == "resend":
            self.stats.resend_requests += 1
            if r.line is None:
                self.on_message("warning", f"firmware asked for a resend without a line number: {text!r}")
                r.line = self._in_flight[0].n if self._in_flight else self._next_n
            self._begin_resync(r.line, why=text)
        elif kind == "busy":
            self.stats.busy += 1
            self._alive()
            if r.user and self.user_wait_since is None and self.held is None:
                self.user_wait_since = time.monotonic()
                self.stats.user_waits += 1
                self._event("user_wait", text)
        elif kind == "action":
            self._on_action(r)
        elif kind == "supervision":
            self.errors.append(f"{text} ({self._context()})")
            self.last_error = text
            self._hold(f"the printer stopped and waits for you ({text}); recover it from its panel")
            self._event("supervision", text)
        elif kind == "wait":
            if self._in_flight and not self._resync:
                self._begin_resync(None, why="firmware says `wait` while lines are in flight")
        elif kind == "temp":
            if any(e.cmd.upper().startswith(_WAITS) for e in self._in_flight):
                self._alive()
        elif kind == "lineerror":
            self.stats.line_errors += 1
            log.debug("line error: %s", text)
        elif kind == "error":
            ctx = self._context()
            self.errors.append(f"{text} ({ctx})")
            self.last_error = text
            self.on_message("error", f"firmware: {text} ({ctx})")
        elif kind == "fatal":
            self._fail(PrinterError(f"the firmware stopped: {text!r} ({self._context()}); the print is stopped, fix the cause and reset the printer"), kind="halted")
        elif kind == "start":
            if self._online.is_set() and self._next_n > 1:
                self._fail(PrinterError(f"the printer reset itself (firmware sent 'start', {self._context()}); the print is stopped — the printer lost its position and heaters"), kind="reset")
        else:
            pos = parse_position(text)
            if pos:
                self.position = pos
            elif text.startswith("FIRMWARE_NAME:"):
                self.firmware = text
            self.on_message("echo", text)

    # ---- the printer's own controls --------------------------------------------
    def _event(self, kind: str, text: str) -> None:
        self.events.append((time.monotonic(), kind, text))
        if len(self.events) > 500:
            del self.events[:100]
        try:
            self.on_event(kind, text)
        except Exception:   # a listener's bug must not break the link
            log.exception("on_event listener failed")

    def _on_action(self, r: Reply) -> None:
        self.stats.actions += 1
        a = r.action
        if a == "paused":
            self._hold("paused on the printer")
        elif a in ("resume", "resumed"):
            self.release()
        elif a == "cancel":
            why = "the printer cancelled the print"
            if self.last_error:
                why += f" after {self.last_error!r}"
            self.cancel(why)
        if a in ("pause", "paused", "resume", "resumed", "cancel"):
            self._event(a, r.text)
        else:   # prompt_begin, notification, ready, start, ...: logged, never fatal
            log.info("printer: %s", r.text)
            self._event("action", r.text)

    def _hold(self, why: str) -> None:
        """Stop writing numbered lines at once (the printer took the print over)."""
        with self._lock:
            if self.held is None:
                self.stats.holds += 1
                self.user_wait_since = None
            self.held = why

    def release(self) -> None:
        """The printer gave the print back: serve a resend it asked for meanwhile, go on."""
        with self._lock:
            if self.held is None:
                return
            self.held = None
            self._last_progress = time.monotonic()
            if self._resync and self._probe_due:
                self._probe_due = False
                self._send_probe()
            self._pump()

    def cancel(self, why: str) -> None:
        """The printer ended the print: nothing more is written (no probe, no stop sequence)."""
        with self._lock:
            if self.cancelled:
                return
            self.cancelled = why
            self.held = why
            self._fail(PrinterError(why), kind="cancelled")

    def waiting_for_user(self) -> bool:
        """The firmware says it waits for the user (M600, a prompt) or holds the print."""
        return self.user_wait_since is not None or self.held is not None

    def wait_job(self, job: "Job", timeout: float) -> None:
        """job.wait(timeout), with the clock stopped while the printer waits for its user."""
        end = time.monotonic() + timeout
        while not job.done.wait(0.05):
            now = time.monotonic()
            if self.waiting_for_user():
                end = max(end, now + 1.0)
            elif now > end:
                raise PrinterError(f"printer did not finish {job.name or 'the commands'} within {timeout:.0f} s")
        if job.error:
            raise job.error

    def _alive(self) -> None:
        """The firmware says it is working: re-arm the ok timeout and a running resync's probe timer."""
        now = time.monotonic()
        self._last_progress = now
        if self._resync:
            self._resync_since = now

    def _context(self) -> str:
        e = self._in_flight[0] if self._in_flight else (self._history[-1] if self._history else None)
        return f"at line N{e.n}: {e.cmd}" if e else "before any line"

    def _ack(self) -> None:
        self._last_progress = time.monotonic()
        if not self._in_flight:
            self.stats.stray_oks += 1
            return
        self._mark_acked(self._in_flight.popleft())
        self._pump()

    def _mark_acked(self, e: _Entry) -> None:
        if e.acked:
            return
        e.acked = True
        job = e.job
        if job is not None:
            job.acked += 1
            if job.exhausted and job.acked >= job.sent:
                self._finish_job(job)

    def _begin_resync(self, target: int | None, why: str) -> None:
        if self._resync:
            if target is not None:
                self._resync_target = target   # the firmware's latest word wins
            return
        self.stats.resyncs += 1
        self._resync_probes = 0
        self._resync = True
        self._resync_target = target
        self._resync_since = time.monotonic()
        log.debug("resync (%s)", why)
        if self.held is not None:
            self._probe_due = True     # the printer holds the print: ask once it lets go
            return
        self._send_probe()

    def _send_probe(self) -> None:
        self._probes_out += 1
        self._resync_probes += 1
        self.stats.probes += 1
        self._resync_since = time.monotonic()
        self._write(PROBE.encode() + b"\n")

    def _end_resync(self) -> None:
        """Every line sent before the probe is now accepted or lost: resend from the target."""
        self._resync = False
        target = self._resync_target
        if target is None:   # timeout: no word from the firmware, resend the oldest unacknowledged line
            target = self._in_flight[0].n if self._in_flight else self._next_n
        self._in_flight.clear()
        if target > self._next_n or (target < self._next_n and not any(e.n == target for e in self._history)):
            oldest = self._history[0].n if self._history else self._next_n
            self._fail(PrinterError(f"the firmware asked for line {target}, which this host cannot resend (kept {oldest}..{self._next_n - 1}); the print is stopped"))
            return
        count = self._resync_count.get(target, 0) + 1
        self._resync_count[target] = count
        if len(self._resync_count) > 64:
            self._resync_count = {k: v for k, v in self._resync_count.items() if k >= target}
        if count > self.max_resyncs_per_line:
            e = next((e for e in self._history if e.n == target), None)
            self._fail(PrinterError(f"line N{target} ({e.cmd if e else '?'}) was refused {count - 1} times; the print is stopped — check the cable and the baud rate"))
            return
        self._replay.clear()
        for e in self._history:
            if e.n < target:
                self._mark_acked(e)
            else:
                self.stats.resent += 1
                self._replay.append(e)
        self._last_progress = time.monotonic()
        self._pump()

    def _check_timeout(self) -> None:
        if self.fatal or self.held is not None:
            return                     # held by the printer's owner: waiting is what they asked for
        now = time.monotonic()
        if self._resync:
            if now - self._resync_since > self.ok_timeout:
                if self._resync_probes >= self.max_probes:
                    self._fail(PrinterError(f"the printer stopped answering ({self._resync_probes} probes in {self._resync_probes * self.ok_timeout:.0f} s, {self._context()}); the print is stopped — check that it is on and connected"), kind="silent")
                    return
                self._send_probe()
        elif self._in_flight and now - self._last_progress > self.ok_timeout:
            self.stats.timeouts += 1
            self.on_message("warning", f"no ok for {self.ok_timeout:g} s ({self._context()}): probing the printer")
            self._begin_resync(None, why="ok timeout")

    def _fail(self, err: PrinterError, quiet: bool = False, kind: str = "host") -> None:
        """Stop everything. `kind` says what a stop can still do: host (the firmware is fine: a
        safe stop can be sent after `recover`), reset (it rebooted), halted, silent, link, closed."""
        with self._lock:
            if self.fatal is None:
                self.fatal = err
                self.fatal_at = time.monotonic()
                err.kind = kind  # type: ignore[attr-defined]
                err.reset = kind == "reset"  # type: ignore[attr-defined]
                if not quiet:
                    self.on_message("fatal", str(err))
            for job in self._jobs:
                job.error = self.fatal
                job.done.set()
            self._jobs.clear()
            self._replay.clear()
            self._in_flight.clear()
            self._resync = False
            self._online.set()

    # ---- after a firmware reset -------------------------------------------------
    def recover(self, timeout: float = 5.0) -> None:
        """After a reset: clear the failure, re-number from scratch (for the safe-off commands)."""
        with self._lock:
            if self.cancelled:
                raise PrinterError(self.cancelled)
            self.fatal = None
            self._in_flight.clear()
            self._replay.clear()
            self._history.clear()
            self._resync = False
            self._probes_out = 0
            self._next_n = 1
            self._resync_count.clear()
        self.run(["M110 N0"], timeout=timeout, name="line-number reset", _raw_m110=True)
