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
wire), dropped oks, spurious resend requests, stalls, a reset or a kill at a line.
Not modelled: the serial baud rate, the RX buffer overflowing, planner timing.
"""
from __future__ import annotations

import math
import os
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


@dataclass
class Executed:
    n: int | None      # line number (None: an unnumbered line such as the host's M105 probe)
    cmd: str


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
                 busy_interval: float = 2.0, temp_interval: float = 1.0, record: bool = True):
        self.delay, self.buffer = delay, buffer
        self.faults = faults or Faults()
        self.rng = random.Random(seed)
        self.ok_after_resend = ok_after_resend
        self.heat_rate = heat_rate                  # deg C per second, both heating and cooling
        self.move_time_scale = move_time_scale      # 0: moves take no time beyond `delay`; 1: real time
        self.busy_interval, self.temp_interval = busy_interval, temp_interval
        self.keep_record = record
        self.executed: list[Executed] = []
        self.log: list[str] = []                    # every line sent to the host (protocol replies)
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
        self._g91 = False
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
            if self._queue and not self._halted:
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
        while len(self._queue) < self.buffer:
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
        self._queue.append((n, cmd))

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
        reply = self._run(cmd)
        self.counts["executed"] += 1
        if self.keep_record:
            self.executed.append(Executed(n, cmd))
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
        elif word == "G90":          # Marlin: G90/G91 set every axis' relative bit, M82/M83 a separate E mode
            self.abs_xyz, self._g91 = True, False
        elif word == "G91":
            self.abs_xyz, self._g91 = False, True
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
        """E is relative after G91 or M83 (Marlin's axis_is_relative(E))."""
        return not (self._g91 or self._m83)

    # ---- views for tests -----------------------------------------------------
    def numbered(self) -> list[str]:
        """The commands of numbered lines, in the order executed (the print as the printer saw it)."""
        return [e.cmd for e in self.executed if e.n is not None]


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
