"""A Marlin-like firmware behind a real pseudo-terminal, for tests and benchmarks.

It reads the host's bytes from the pty master exactly as Marlin's
`get_serial_commands` does: a numbered line must carry N = last N + 1 (M110 is
exempt and sets it) and a matching `*checksum`, else it answers
``Error:<reason>, Last Line: <n>``, throws away what is waiting in its receive
buffer and asks ``Resend: <n+1>`` (then ``ok``, as Prusa-Firmware does; Marlin 2
sends no ok: ``ok_after_resend=False``). Unnumbered lines run unchecked (as on
Marlin). It queues up to `buffer` commands (Marlin's BUFSIZE, 4), executes them
one after another, each taking `delay` seconds (default 1 ms; no baud limit), and
answers ``ok`` after each. It tracks position, E, temperatures (simulated heating
for M104/M109/M140/M190), fan, motors and M486 objects, and records every command
it executes, in order, so a test can check what the printer did.

Faults on demand (`Faults`): corrupted bytes in received numbered lines (as on the
wire), dropped oks, spurious resend requests, stalls, a reset or a kill at a line,
a recoverable thermal stop, an error followed by a cancel.

The printer's own controls, as Prusa-Firmware 3.x has them during a USB print
(called from a test, from any thread; they run on the firmware's thread):
`lcd_pause()` (sends `// action:pause`; the host answers M601), `lcd_resume()`
(back to the saved position, `Resend:` the oldest line not run, `ok`,
`// action:resumed`), `lcd_stop()` (`// action:cancel`, queue dropped, heaters
and motors off), `lcd_filament_change()` (an M600 queued behind what was
received), `runout()` (an M600 at the front of the queue); M600 waits for
`user_continue()` (or `m600_wait` s) saying `echo:busy: paused for user`. The
LCD offers Pause and Stop only while a G command arrived within `usb_timeout`
seconds (the 10 s rule): `menu_refused` counts presses it ignored, `menu_lost`
the gaps longer than that between G commands while printing. M601 saves the
state and parks (`// action:paused`); a thermal stop (`Faults.thermal_at`) does
the same with the last `planner` moves un-run (their lines asked for again).
M862.1/.3 and M115 U answer as configured (`printer_model`, `nozzle`,
`check_mode`, `version`).

Its modal state (position, G90/G91, M82/M83 with Prusa-Firmware's rule that G90/G91
leave E alone, G92) is its own small model, written apart from `gcode.machine` on
purpose: it is the independent test double the host's model (`Modal`, the `prusa`
flavour of `gcode.machine`) is checked against, so a mistake in the shared model
cannot hide in both.
"""
from __future__ import annotations

import math
import os
import queue
import random
import re
import select
import threading
import time
import tty
from dataclasses import dataclass, field

AMBIENT = 21.0
_WORD = re.compile(r"([A-Za-z])\s*(\"[^\"]*\"|[-+]?\d*\.?\d*)")


@dataclass
class Faults:
    corrupt_rate: float = 0.0          # fraction of received numbered lines with one byte changed
    drop_ok_rate: float = 0.0          # fraction of executed commands whose ok is not sent
    spurious_resend_rate: float = 0.0  # fraction of good numbered lines refused anyway
    corrupt_at: set[int] = field(default_factory=set)   # line numbers corrupted on their first arrival
    drop_ok_at: set[int] = field(default_factory=set)   # line numbers whose ok is lost
    stall_at: dict[int, float] = field(default_factory=dict)  # line N -> seconds of silence before it runs
    reset_at: int | None = None        # after running line N the firmware reboots (sends `start`)
    kill_at: int | None = None         # running line N halts the firmware (`Error:Printer halted. kill() called!`)
    thermal_at: int | None = None      # after line N: a recoverable thermal stop (pause, supervision required)
    error_cancel_at: int | None = None  # after line N: an Error: line, then the firmware cancels the print


@dataclass
class Executed:
    n: int | None      # line number (None: an unnumbered line such as the host's M105 probe)
    cmd: str
    undone: bool = False   # it was still in the planner when the print was paused: run again after the resume


def _ver(text: str) -> tuple:
    return tuple(int(x) for x in re.findall(r"\d+", text)[:3])


def _words(cmd: str) -> dict[str, str]:
    return {k.upper(): v for k, v in _WORD.findall(cmd)}


def _num(words: dict[str, str], key: str, default: float | None = None) -> float | None:
    v = words.get(key)
    if v is None or v == "" or v.startswith('"'):
        return default
    try:
        return float(v)
    except ValueError:
        return default


class FakeFirmware:
    def __init__(self, *, delay: float = 0.001, buffer: int = 4, faults: Faults | None = None, seed: int = 1,
                 ok_after_resend: bool = True, heat_rate: float = 2000.0, move_time_scale: float = 0.0,
                 busy_interval: float = 2.0, temp_interval: float = 1.0, record: bool = True,
                 action_prefix: str = "// action:", usb_timeout: float = 10.0, planner: int = 0,
                 m600_wait: float | None = None, printer_model: str = "MK3S", nozzle: float = 0.4,
                 check_mode: str = "warn", version: str = "3.13.3", check_wait: float = 0.5,
                 thermal_text: str = "Error:Printer stopped due to errors. Supervision required."):
        self.delay, self.buffer = delay, buffer
        self.faults = faults or Faults()
        self.rng = random.Random(seed)
        self.ok_after_resend = ok_after_resend
        self.heat_rate = heat_rate                  # deg C per second, both heating and cooling
        self.move_time_scale = move_time_scale      # 0: moves take no time beyond `delay`; 1: real time
        self.busy_interval, self.temp_interval = busy_interval, temp_interval
        self.keep_record = record
        self.action_prefix = action_prefix          # "// action:" (Prusa 3.10-3.13) or "//action:" (newer, Marlin 2)
        self.usb_timeout = usb_timeout
        self.planner = planner                      # moves still queued in the planner when a stop hits
        self.m600_wait = m600_wait                  # None: M600 waits for user_continue()
        self.printer_model, self.nozzle, self.check_mode = printer_model, nozzle, check_mode
        self.version, self.check_wait = version, check_wait
        self.thermal_text = thermal_text
        self.executed: list[Executed] = []
        self.log: list[str] = []                    # every line sent to the host (protocol replies)
        self.said: list[tuple[float, str]] = []     # (time.monotonic(), line) of every line sent
        self.rx: list[tuple[float, int | None, str]] = []   # (time, N, command) of every line received
        self.paused = False                         # the print is paused (M601, thermal stop)
        self.stopped = False                        # stopped for supervision (thermal): input dropped
        self.cancelled_print = False                # Stop on the LCD (or a cancel) ended the print
        self.cancel_index: int | None = None
        self.while_paused: list[str] = []           # numbered lines that arrived while paused (dropped)
        self.after_cancel: list[str] = []           # numbered lines that arrived after a cancel
        self.menu_refused = 0
        self.menu_lost = 0
        self.m600s = 0
        self._last_g: float | None = None
        self._saved: dict | None = None
        self._lcd: queue.SimpleQueue = queue.SimpleQueue()
        self._user = threading.Event()
        self._after: list[list] = []                # [commands left, action] (test triggers)
        self.counts = {"received": 0, "executed": 0, "corrupted": 0, "dropped_oks": 0, "spurious_resends": 0,
                       "line_errors": 0, "resets": 0, "busy": 0, "idle_starts": 0}
        self._boot()
        self.master = self.slave = -1
        self.path = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._halted = False
        self._clock = 0.0
        self._backlog = False

    # ---- machine state -------------------------------------------------------
    def _boot(self) -> None:
        self.last_n = 0
        self.pos = {"X": 0.0, "Y": 0.0, "Z": 0.0, "E": 0.0}
        self.abs_xyz = True
        self._m83 = False
        self.feedrate = 1500.0
        self.temp = {"T": AMBIENT, "B": AMBIENT}
        self.target = {"T": 0.0, "B": 0.0}
        self.fan = 0
        self.motors_on = False
        self.homed = False
        self.objects: dict[int, str] = {}
        self.cancelled: set[int] = set()
        self.current_object: int | None = None
        self._t_heat = time.monotonic()
        self._rx = b""
        self._queue: list[tuple[int | None, str]] = []
        self._recent: list[tuple[int | None, str, dict]] = []
        self._last_run_n = 0
        self._next_stop_busy = 0.0

    # ---- pty ---------------------------------------------------------------
    def start(self) -> str:
        """Open the pty, start answering in a thread; returns the port path for the host."""
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)       # no echo, no CR/LF mangling before a host configures it
        self.path = os.ttyname(self.slave)
        self._thread = threading.Thread(target=self.serve, name="fakefw", daemon=True)
        self._thread.start()
        return self.path

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=2)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()

    def say(self, text: str) -> None:
        self.log.append(text)
        self.said.append((time.monotonic(), text))
        data = (text + "\n").encode()
        while data and not self._stop.is_set():
            try:
                k = os.write(self.master, data)
                data = data[k:]
            except BlockingIOError:
                select.select([], [self.master], [], 0.05)
            except OSError:
                return

    # ---- main loop -----------------------------------------------------------
    def serve(self) -> None:
        self.say("start")
        self.say("echo: clp fake firmware (Marlin-like)")
        while not self._stop.is_set():
            self._read(0.05 if not self._queue else 0.0)
            self._service()
            if self._queue and not self._halted and not self.paused:
                n, cmd = self._queue.pop(0)
                self._execute(n, cmd)
                self._read(0.0)
                self._backlog = bool(self._queue)

    def _read(self, timeout: float) -> None:
        try:
            r, _, _ = select.select([self.master], [], [], timeout)
        except (OSError, ValueError):
            self._stop.set()
            return
        if r:
            try:
                data = os.read(self.master, 65536)
            except OSError:          # no host has the port open (EIO on Linux)
                time.sleep(0.01)
                return
            if self._halted:
                return
            self._rx += data
        self._parse_rx()

    def _parse_rx(self) -> None:
        while len(self._queue) < self.buffer or self.paused or self.cancelled_print:
            i = self._rx.find(b"\n")
            j = self._rx.find(b"\r")
            if j >= 0 and (i < 0 or j < i):
                i = j
            if i < 0:
                return
            raw, self._rx = self._rx[:i], self._rx[i + 1:]
            self._receive(raw)

    def _flush_rx(self) -> None:
        """Marlin's gcode_line_error: read and drop whatever is waiting."""
        self._rx = b""
        while True:
            r, _, _ = select.select([self.master], [], [], 0)
            if not r:
                return
            try:
                if not os.read(self.master, 65536):
                    return
            except OSError:
                return

    def _line_error(self, msg: str) -> None:
        self.counts["line_errors"] += 1
        self.say(f"Error:{msg}, Last Line: {self.last_n}")
        self._flush_rx()
        self.say(f"Resend: {self.last_n + 1}")
        if self.ok_after_resend:
            self.say("ok")

    def _receive(self, raw: bytes) -> None:
        if raw.lstrip().startswith(b"N"):
            f = self.faults
            m = re.match(rb"\s*N(\d+)", raw)
            hit = bool(m and int(m.group(1)) in f.corrupt_at)
            if hit:
                f.corrupt_at.discard(int(m.group(1)))
            if (hit or (f.corrupt_rate and self.rng.random() < f.corrupt_rate)) and len(raw) > 2:
                k = self.rng.randrange(1, len(raw))
                b = bytearray(raw)
                b[k] = self.rng.choice([c for c in range(32, 127) if c != b[k]])
                raw = bytes(b)
                self.counts["corrupted"] += 1
        text = raw.decode("ascii", "replace")
        i = text.find(";")
        if i >= 0:
            text = text[:i]
        cmd = text.strip()
        if not cmd:
            return
        self.counts["received"] += 1
        n = None
        if self.cancelled_print and cmd.startswith("N"):
            self.after_cancel.append(cmd)
            return
        if self.paused and cmd.startswith("N"):
            # paused (M601 / thermal stop): the printer takes no new line; they are asked for again
            self.while_paused.append(cmd)
            if self.stopped:
                self.say(self.thermal_text)
                self.say(f"Resend: {self._saved['n'] + 1 if self._saved else self.last_n + 1}")
                self.say("ok")
            return
        if cmd.startswith("N"):
            npos = 0
            is_m110 = "M110" in cmd
            if is_m110:
                k = cmd.find("N", 4)
                if k >= 0:
                    npos = k
            m = re.match(r"[-+]?\d+", cmd[npos + 1:])
            n = int(m.group()) if m else 0
            if n != self.last_n + 1 and not is_m110:
                self._line_error("Line Number is not Last Line Number+1")
                return
            star = cmd.rfind("*")
            if star < 0:
                self._line_error("No Checksum with line number")
                return
            cs = 0
            for c in cmd[:star].encode("ascii", "replace"):
                cs ^= c
            m = re.match(r"\d+", cmd[star + 1:])
            if not m or int(m.group()) != cs:
                self._line_error("checksum mismatch")
                return
            if self.faults.spurious_resend_rate and self.rng.random() < self.faults.spurious_resend_rate:
                self.counts["spurious_resends"] += 1
                self._line_error("checksum mismatch")
                return
            self.last_n = n
            cmd = cmd[:star]
            sp = cmd.find(" ")
            cmd = cmd[sp + 1:].strip() if sp > 0 else ""
            if not cmd:
                return
        if cmd.upper().startswith("M112"):      # emergency: handled on receipt, as Marlin does
            self._kill("M112 emergency stop")
            return
        self.rx.append((time.monotonic(), n, cmd))
        if cmd[:1].upper() == "G":
            now = time.monotonic()
            if self._last_g is not None and now - self._last_g > self.usb_timeout and not self.paused:
                self.menu_lost += 1            # the LCD dropped Pause/Stop from its menu meanwhile
            self._last_g = now
        if self.paused:                        # M105 probes and other unnumbered lines still answered
            reply = self._run(cmd)
            for line in reply:
                self.say(line)
            return
        self._queue.append((n, cmd))

    # ---- the printer's own controls (LCD, M600, M601, stops) -----------------------
    def _call(self, fn) -> None:
        """Run `fn` on the firmware's thread (between commands, or during a wait)."""
        self._lcd.put(fn)

    def _service(self) -> None:
        while True:
            try:
                fn = self._lcd.get_nowait()
            except queue.Empty:
                break
            fn()
        if self.stopped:
            now = time.monotonic()
            if now >= self._next_stop_busy:
                self.counts["busy"] += 1
                self.say("echo:busy: paused for user")
                self._next_stop_busy = now + self.busy_interval

    def _action(self, name: str) -> None:
        self.say(f"{self.action_prefix}{name}")

    def _usb_printing(self) -> bool:
        """Prusa's usb_timer: a G command in the last usb_timeout s (kept running while paused)."""
        return self.paused or (self._last_g is not None and time.monotonic() - self._last_g < self.usb_timeout)

    def menu_has_pause(self) -> bool:
        return self._usb_printing() and not self.cancelled_print

    def lcd_pause(self) -> None:
        """Pause on the LCD during a USB print: the firmware asks the host (`// action:pause`)."""
        def go():
            if self.paused or self.cancelled_print:
                return
            if not self._usb_printing():
                self.menu_refused += 1
                return
            self._action("pause")
        self._call(go)

    def lcd_resume(self) -> None:
        self._call(self._resume)

    def lcd_stop(self) -> None:
        def go():
            if self.cancelled_print:
                return
            if not self._usb_printing():
                self.menu_refused += 1
                return
            self._print_stop()
        self._call(go)

    def lcd_filament_change(self) -> None:
        """Change filament from the LCD: an M600 queued behind the commands already received."""
        self._call(lambda: self._queue.append((None, "M600")))

    def runout(self) -> None:
        """The filament sensor: an M600 at the front of the queue."""
        self._call(lambda: self._queue.insert(0, (None, "M600")))

    def user_continue(self) -> None:
        """The user confirms on the LCD (filament loaded)."""
        self._user.set()

    def kill_now(self) -> None:
        self._call(lambda: self._kill("kill() called"))

    def after(self, commands: int, action) -> None:
        """Run `action` (e.g. fw.lcd_pause) once `commands` more commands were executed."""
        self._call(lambda: self._after.append([commands, action]))

    def _save_and_park(self, undo: int) -> None:
        """stop_and_save_print_to_ram + park: the line to go on from, the position, then aside.
        The last `undo` moves were still in the planner: they did not run, they are asked for again."""
        recent = [r for r in self._recent if r[0] is not None]
        k = 0
        while k < min(undo, len(recent)) and recent[-1 - k][1][:3].upper() in ("G0 ", "G1 "):
            k += 1
        if k:
            first = recent[-k]
            saved_n, pos = first[0] - 1, dict(first[2])
            undone = {r[0] for r in recent[-k:]}
            for e in reversed(self.executed[-4 * k - 8:]):
                if e.n in undone:
                    e.undone = True
            self.pos = dict(pos)
        else:
            saved_n = self._last_run_n
        self._queue = [q for q in self._queue if q[0] is None]
        self._saved = {"n": saved_n, "pos": dict(self.pos)}
        self.pos["E"] -= 1.0                      # retract (default_retraction)
        self.pos["Z"] += 2.0
        self.pos["X"], self.pos["Y"] = 50.0, 190.0   # X_PAUSE_POS, Y_PAUSE_POS
        self.paused = True

    def _resume(self) -> None:
        if not self.paused or self._saved is None:
            return
        self.pos = dict(self._saved["pos"])
        self.paused = self.stopped = False
        self.last_n = self._saved["n"]
        self._rx = b""
        self._flush_rx()
        self.say(f"Resend: {self.last_n + 1}")
        self.say("ok")
        self._action("resumed")
        self._saved = None

    def _thermal_stop(self) -> None:
        """A recoverable thermal error (Prusa-Firmware's ThermalStop with recovery): pause, wait."""
        self.say(self.thermal_text)
        self._save_and_park(self.planner)
        self.stopped = True
        self._next_stop_busy = time.monotonic() + self.busy_interval
        self._action("paused")

    def _print_stop(self) -> None:
        """Stop print on the LCD: cancel for the host, planner and queue dropped, cool down, park."""
        self._action("cancel")
        self.cancelled_print = True
        self.cancel_index = len(self.executed)     # what ran after: self.executed[cancel_index:]
        self.paused = self.stopped = False
        self._queue.clear()
        self._flush_rx()
        self.target = {"T": 0.0, "B": 0.0}
        self.fan = 0
        self.pos["Z"] += 10.0
        self.motors_on = False

    def _user_wait(self, seconds: float | None) -> None:
        """Wait for the user on the LCD, saying so every busy_interval (no serial input meanwhile)."""
        self._user.clear()
        end = None if seconds is None else time.monotonic() + seconds
        next_busy = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self._user.is_set() or (end is not None and now >= end):
                return
            if now >= next_busy:
                self.counts["busy"] += 1
                self.say("echo:busy: paused for user")
                next_busy = now + self.busy_interval
            self._service()
            time.sleep(0.005)

    # ---- execution -----------------------------------------------------------
    def _wait(self, seconds: float, busy: bool = False) -> None:
        """Let time pass while a command runs. Like Marlin, no serial input is read meanwhile
        (it waits in the receive buffer); `busy` says ``echo:busy: processing`` every busy_interval."""
        end = time.monotonic() + seconds
        next_busy = time.monotonic() + self.busy_interval
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= end:
                return
            self._service()
            if busy and now >= next_busy:
                self.counts["busy"] += 1
                self.say("echo:busy: processing")
                next_busy = now + self.busy_interval
            time.sleep(max(0.0, min(end, next_busy if busy else end, now + 0.05) - now))

    def _execute(self, n: int | None, cmd: str) -> None:
        f = self.faults
        if n is not None and n in f.stall_at:
            self._wait(f.stall_at.pop(n))
        if n is not None and n == f.kill_at:
            self._kill("kill() called")
            return
        if self.delay:
            # Processing time runs on a clock: a command that was already queued when the last
            # one finished starts when that one was due to finish, so an overshooting sleep is
            # made up and back-to-back commands average `delay`; a command that found the
            # firmware idle takes the full `delay` from now.
            now = time.monotonic()
            if not self._backlog:
                self.counts["idle_starts"] += 1
            self._clock = (self._clock if self._backlog else now) + self.delay
            if self._clock > now:
                self._wait(self._clock - now)
        pos_before = dict(self.pos)
        if n is not None:
            self._last_run_n = n
        reply = self._run(cmd)
        self.counts["executed"] += 1
        if self.keep_record:
            self.executed.append(Executed(n, cmd))
        self._recent.append((n, cmd, pos_before))
        del self._recent[:-max(1, self.planner + 1)]
        if n is not None and n == f.reset_at:
            self.counts["resets"] += 1
            self._boot()
            self._flush_rx()
            self.say("start")
            self.say("echo: External Reset")
            return
        for line in reply[:-1]:
            self.say(line)
        last = reply[-1] if reply else ""
        if (n is not None and n in f.drop_ok_at) or (f.drop_ok_rate and self.rng.random() < f.drop_ok_rate):
            f.drop_ok_at.discard(n)
            self.counts["dropped_oks"] += 1
            if last != "ok":
                self.say(last[3:].strip() or "ok")   # keep the report, lose the ok
            return
        self.say(last or "ok")
        if n is not None and n == f.thermal_at:
            f.thermal_at = None
            self._thermal_stop()
        if n is not None and n == f.error_cancel_at:
            f.error_cancel_at = None
            self.say("Error:Crash detected: print cannot go on")
            self._print_stop()
        for t in list(self._after):
            t[0] -= 1
            if t[0] <= 0:
                self._after.remove(t)
                t[1]()

    def _kill(self, why: str) -> None:
        self._halted = True
        self._queue.clear()
        self.target = {"T": 0.0, "B": 0.0}
        self.say(f"Error:Printer halted. {why}")
        self.say("!! Printer halted. kill() called!")

    def _temps(self) -> None:
        now = time.monotonic()
        dt, self._t_heat = now - self._t_heat, now
        for h in ("T", "B"):
            goal = self.target[h] if self.target[h] > 0 else AMBIENT
            step = self.heat_rate * dt
            cur = self.temp[h]
            self.temp[h] = min(goal, cur + step) if goal > cur else max(goal, cur - step)

    def temp_report(self) -> str:
        self._temps()
        return (f"T:{self.temp['T']:.2f} /{self.target['T']:.2f} B:{self.temp['B']:.2f} /{self.target['B']:.2f} "
                f"@:{127 if self.target['T'] > self.temp['T'] else 0} B@:{127 if self.target['B'] > self.temp['B'] else 0}")

    def _heat_wait(self, h: str) -> None:
        next_report = 0.0
        while not self._stop.is_set():
            self._temps()
            if abs(self.temp[h] - (self.target[h] or AMBIENT)) < 0.5:
                return
            now = time.monotonic()
            if now >= next_report:
                self.say(" " + self.temp_report() + " W:?")
                next_report = now + self.temp_interval
            self._wait(min(0.01, self.temp_interval))

    def _run(self, cmd: str) -> list[str]:
        word = cmd.split(None, 1)[0].upper()
        w = _words(cmd[len(word):])
        if word in ("G0", "G1", "G2", "G3"):
            return self._move(w)
        if word == "G28":
            for a in ("X", "Y", "Z"):
                if not any(k in w for k in "XYZ") or a in w:
                    self.pos[a] = 0.0
            self.homed = self.motors_on = True
        elif word == "G90":          # Prusa-Firmware: G90/G91 set X/Y/Z's relative bits, M82/M83 the E mode
            self.abs_xyz = True
        elif word == "G91":
            self.abs_xyz = False
        elif word == "M82":
            self._m83 = False
        elif word == "M83":
            self._m83 = True
        elif word == "G92":
            for a in "XYZE":
                v = _num(w, a)
                if v is not None:
                    self.pos[a] = v
        elif word in ("M104", "M109", "M140", "M190"):
            h = "T" if word in ("M104", "M109") else "B"
            s = _num(w, "S", _num(w, "R"))
            if s is not None:
                self._temps()
                self.target[h] = s
            if word in ("M109", "M190") and s is not None:
                self._heat_wait(h)
        elif word == "M105":
            return ["ok " + self.temp_report()]
        elif word == "M106":
            self.fan = int(_num(w, "S", 255))
        elif word == "M107":
            self.fan = 0
        elif word in ("M84", "M18"):
            self.motors_on = False
        elif word == "M17":
            self.motors_on = True
        elif word == "M114":
            p = self.pos
            return [f"X:{p['X']:.2f} Y:{p['Y']:.2f} Z:{p['Z']:.2f} E:{p['E']:.2f} Count X:{p['X']:.2f} Y:{p['Y']:.2f} Z:{p['Z']:.2f}", "ok"]
        elif word == "M115" and ("U" in w or "V" in w):
            if "U" in w and _ver(w["U"]) > _ver(self.version):
                return [f"echo:New firmware version available: {w['U']} (this printer has {self.version})", "ok"]
            return ["ok"]
        elif word == "M600":
            self.m600s += 1
            self.pos["Z"] += 2.0
            self._user_wait(self.m600_wait)
            self.pos["Z"] -= 2.0
        elif word == "M601":
            if not self.paused:
                self._save_and_park(0)
                self._action("paused")
        elif word in ("M862.1", "M862.3"):
            return self._check(word, w, cmd)
        elif word == "M115":
            return ["FIRMWARE_NAME:clp-fakefw (Marlin-like) PROTOCOL_VERSION:1.0 MACHINE_TYPE:sim EXTRUDER_COUNT:1", "ok"]
        elif word == "M113":
            return [f"echo:M113 S{self.busy_interval:g}", "ok"]
        elif word == "M110":
            v = _num(w, "N")
            if v is not None:
                self.last_n = int(v)
        elif word == "M486":
            self._m486(w, cmd)
        elif word in ("M400", "M117", "M201", "M203", "M204", "M205", "M221", "M220", "M900", "M907", "M862.3",
                      "M862.1", "M115", "G21", "M73", "M75", "M76", "M77", "G4", "M600", "M601", "G29", "G80", "G81",
                      "M211", "M862.2", "M862.4", "M862.5", "M862.6", "M555", "M142", "M593", "M302", "M92", "M301", "M304"):
            if word == "G4":
                ms = _num(w, "P", 0) or 0
                secs = (_num(w, "S", 0) or 0) + ms / 1000.0
                self._wait(secs * self.move_time_scale, busy=True)
        else:
            return [f'echo:Unknown command: "{cmd}"', "ok"]
        return ["ok"]

    def _check(self, word: str, w: dict[str, str], cmd: str) -> list[str]:
        """PrusaSlicer's start checks: nozzle (M862.1) and printer model (M862.3)."""
        nozzle = word == "M862.1"
        if "Q" in w:
            return [f"{self.nozzle:.2f}" if nozzle else self.printer_model, "ok"]
        given = w.get("P", "").strip('"').strip()
        if nozzle:
            ok = _num(w, "P") is not None and abs(_num(w, "P") - self.nozzle) < 0.005
            what = "Printer nozzle diameter differs from the G-code."
        else:
            ok = given.upper() == self.printer_model.upper()
            what = "Printer model differs from the G-code."
        if ok or self.check_mode == "none":
            return ["ok"]
        if self.check_mode == "strict":
            self.say(f"echo:{what} Print cancelled.")
            self._print_stop()
            return ["ok"]
        self.say(f"echo:{what} Continue?")
        self._user_wait(self.check_wait)    # Prusa: a prompt with a timeout
        return ["ok"]

    def _m486(self, w: dict[str, str], cmd: str) -> None:
        if "S" in w:
            s = int(_num(w, "S", -1))
            self.current_object = s if s >= 0 else None
            m = re.search(r'A\s*"?([^"]*)"?', cmd)
            if s >= 0:
                self.objects.setdefault(s, m.group(1).strip() if m else f"object{s}")
        if "P" in w:
            self.cancelled.add(int(_num(w, "P", -1)))
        if "C" in w and self.current_object is not None:
            self.cancelled.add(self.current_object)

    def _move(self, w: dict[str, str]) -> list[str]:
        f = _num(w, "F")
        if f:
            self.feedrate = f
        start = dict(self.pos)
        for a in "XYZ":
            v = _num(w, a)
            if v is not None:
                self.pos[a] = v if self.abs_xyz else self.pos[a] + v
        v = _num(w, "E")
        if v is not None:
            self.pos["E"] = v if self.abs_e else self.pos["E"] + v
        if any(a in w for a in "XYZE"):
            self.motors_on = True
        if self.move_time_scale:
            d = math.dist([start[a] for a in "XYZ"], [self.pos[a] for a in "XYZ"]) or abs(self.pos["E"] - start["E"])
            secs = d / max(self.feedrate / 60.0, 1e-6) * self.move_time_scale
            if secs > 0:
                self._wait(secs, busy=secs > self.busy_interval)
        return ["ok"]

    @property
    def abs_e(self) -> bool:
        """E is relative after M83 only: Prusa-Firmware 3.x's G90/G91 change X, Y and Z and
        leave E intact (written here apart from gcode.machine on purpose: see the module doc)."""
        return not self._m83

    # ---- views for tests -----------------------------------------------------
    def numbered(self) -> list[str]:
        """The commands of numbered lines, in the order executed (the print as the printer saw it)."""
        return [e.cmd for e in self.executed if e.n is not None]

    def effective(self) -> list[str]:
        """As numbered(), without the moves a pause un-ran (they ran again after the resume)."""
        return [e.cmd for e in self.executed if e.n is not None and not e.undone]


# ---------------------------------------------------------------- in a child process (benchmarks)
def _child(kwargs: dict) -> None:
    """`python -m clp_klipper.hosts.marlin.fakefw '{json kwargs}'`: one JSON request per stdin line."""
    import json
    import sys

    faults = kwargs.pop("faults", None)
    fw = FakeFirmware(faults=Faults(**faults) if faults else None, **kwargs)

    def reply(obj) -> None:
        sys.stdout.write(json.dumps(obj) + "\n")
        sys.stdout.flush()

    reply(fw.start())
    for line in sys.stdin:
        msg = json.loads(line)
        if msg == "clear":
            fw.executed.clear()
            reply(True)
        elif msg == "numbered":
            reply(fw.numbered())
        elif msg == "counts":
            reply(dict(fw.counts))
        elif isinstance(msg, list) and msg[0] == "faults":
            fw.faults = Faults(**msg[1])
            reply(True)
        else:
            break
    fw.stop()
    reply(True)


class FirmwareProcess:
    """A FakeFirmware in its own process, so it does not share the host's interpreter lock."""

    def __init__(self, **kwargs):
        import json
        import subprocess
        import sys

        self._json = json
        self._proc = subprocess.Popen([sys.executable, "-m", __name__, json.dumps(kwargs)], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, text=True, bufsize=1)
        self.path: str = self._read()

    def _read(self):
        line = self._proc.stdout.readline()
        if not line:
            raise RuntimeError("the simulated firmware process ended")
        return self._json.loads(line)

    def _ask(self, msg):
        self._proc.stdin.write(self._json.dumps(msg) + "\n")
        self._proc.stdin.flush()
        return self._read()

    def clear(self) -> None:
        self._ask("clear")

    def numbered(self) -> list[str]:
        return self._ask("numbered")

    def counts(self) -> dict:
        return self._ask("counts")

    def set_faults(self, **faults) -> None:
        self._ask(["faults", faults])

    def stop(self) -> None:
        if self._proc.poll() is None:
            try:
                self._ask("stop")
            except (OSError, RuntimeError, ValueError):
                pass
        try:
            self._proc.wait(timeout=5)
        except Exception:
            self._proc.kill()
            self._proc.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


if __name__ == "__main__":
    import json
    import sys

    _child(json.loads(sys.argv[1]) if len(sys.argv) > 1 else {})
