"""Marlin host throughput against Printrun's printcore, on one file and one simulated firmware.

The simulated firmware (its own process, behind a real pty) takes 1 ms per command
and has no baud limit, so lines/s measure the host. Three runs on the same lines:
this host one line in flight, this host with a window of 4 (Marlin's BUFSIZE), and
printcore (PyPI Printrun, the host the paper used; it polls for each `ok` in 1 ms
sleeps). Every run is checked on the firmware side: each line exactly once, in order.
Then two fault runs (1 % of lines corrupted, 1 % of oks dropped) count lines lost
and duplicated (target: zero).

Then the printer's own controls (`marlin_event_*`): one print of the bellows' first
layers against the simulated firmware (in this process: its thread shares the
interpreter lock, so the figures are upper bounds), with an LCD pause and resume,
an LCD filament change, a recoverable thermal stop and its recovery, a slow layer
turn (the 10 s rule), an LCD stop; then a kill. For each, milliseconds from the
firmware's line to the host's reaction, measured on one clock: the M601 sent for a
pause asked on the LCD, the hold for `paused` / a supervision stop, the first line
again after `resumed`, the progress line's user wait for M600, the stop for a
cancel or a kill; plus the numbered lines that still reached the firmware after a
pause or cancel (the window on its way) and the longest gap between G commands
while the host held a layer (the LCD keeps Pause/Stop under 10 s).
"""
from __future__ import annotations

import collections
import gzip
import os
import tempfile
import time
from pathlib import Path

from ..hosts.marlin.fakefw import FakeFirmware, Faults, FirmwareProcess
from ..hosts.marlin.protocol import MarlinLink, clean

NAME = "marlin"
DATA = Path(__file__).resolve().parent.parent / "data"


def _lines(n: int) -> list[str]:
    """The first n commands of the bellows print from its first layer on (moves, not heat-up)."""
    out: list[str] = []
    started = False
    with gzip.open(DATA / "bellow_0.3.gcode.gz", "rt") as f:
        for raw in f:
            if raw.startswith(";LAYER_CHANGE"):
                started = True
            if not started:
                continue
            c = clean(raw)
            if c and not c.startswith(("M105", "M110", "M117")):
                out.append(c)
                if len(out) >= n:
                    break
    return out


def _check(expected: list[str], got: list[str]) -> tuple[int, int, bool]:
    """(lost, duplicated, in order) of the firmware's executed lines against the file's."""
    got = [g for g in got if not g.startswith("M110")]
    e, g = collections.Counter(expected), collections.Counter(got)
    lost = sum((e - g).values())
    dup = sum((g - e).values())
    return lost, dup, got == expected


def _ours(fw: FirmwareProcess, lines: list[str], window: int, ok_timeout: float = 2.0) -> tuple[float, dict]:
    fw.clear()
    with MarlinLink(fw.path, window=window, ok_timeout=ok_timeout) as link:
        link.open()
        fw.clear()
        idle0 = fw.counts()["idle_starts"]
        c0, t0 = time.process_time(), time.perf_counter()
        link.run(lines, timeout=600)
        dt = time.perf_counter() - t0
        stats = vars(link.stats).copy()
        stats["cpu_s"] = time.process_time() - c0
        stats["fw_idle_starts"] = fw.counts()["idle_starts"] - idle0
    return dt, stats


def _printcore(fw: FirmwareProcess, path: str, lines: list[str]) -> float | None:
    try:
        from printrun import gcoder
        from printrun.printcore import printcore
    except Exception:
        return None
    import logging

    logging.getLogger().setLevel(logging.ERROR)
    fw.clear()
    p = printcore(fw.path, 115200)
    try:
        end = time.monotonic() + 20
        while not p.online:
            if time.monotonic() > end:
                raise RuntimeError("printcore did not come online")
            time.sleep(0.01)
        with open(path) as f:
            gcode = gcoder.LightGCode([ln.rstrip("\n") for ln in f])
        fw.clear()
        c0, t0 = time.process_time(), time.perf_counter()
        p.startprint(gcode)
        while p.printing:          # coarse: this loop's CPU is counted with printcore's
            time.sleep(0.005)
        dt = time.perf_counter() - t0
        _printcore.cpu_s = time.process_time() - c0
        end = time.monotonic() + 5
        while p.print_thread is not None and time.monotonic() < end:   # its print thread restarts the sender
            time.sleep(0.01)
        time.sleep(0.05)
        return dt
    finally:
        try:
            p.disconnect()
        except RuntimeError:
            pass


def run(quick: bool = False) -> dict:
    n = 1000 if quick else 3000
    reps = 2      # runs interleaved, best of each kept: the same treatment for all three hosts
    lines = _lines(n)
    out: dict[str, object] = {"marlin_lines": len(lines), "marlin_fw_delay_ms": 1.0, "marlin_runs_each": reps}
    with tempfile.TemporaryDirectory() as tmp, FirmwareProcess(delay=0.001) as fw:
        path = os.path.join(tmp, "bench.gcode")
        with open(path, "w") as f:
            f.write("\n".join(lines) + "\n")
        best: dict[str, float] = {}
        cpu: dict[str, float] = {}
        starved: dict[str, int] = {}
        exact: dict[str, bool] = {}
        peer_error = None
        for _ in range(reps):
            for key, window in (("marlin", 1), ("marlin_window", 4)):
                dt, st = _ours(fw, lines, window)
                lost, dup, order = _check(lines, fw.numbered())
                if dt < best.get(key, float("inf")):
                    best[key], cpu[key], starved[key] = dt, st["cpu_s"], st["fw_idle_starts"]
                exact[key] = exact.get(key, True) and lost == dup == 0 and order
            if peer_error is None:
                try:
                    dtp = _printcore(fw, path, lines)
                except Exception as exc:   # the peer failing must not hide our figures
                    peer_error = f"error: {type(exc).__name__}: {exc}"
                    continue
                if dtp is None:
                    peer_error = "missing (.venv/bin/pip install --no-deps Printrun)"
                    continue
                lost, dup, order = _check(lines, fw.numbered())
                if dtp < best.get("printcore", float("inf")):
                    best["printcore"], cpu["printcore"] = dtp, _printcore.cpu_s
                exact["printcore"] = exact.get("printcore", True) and lost == dup == 0 and order
        for key in ("marlin", "marlin_window"):
            out[f"{key}_lines_per_s"] = round(len(lines) / best[key], 1)
            out[f"{key}_exact"] = exact[key]
            out[f"{key}_host_cpu_us_per_line"] = round(1e6 * cpu[key] / len(lines), 1)
        # commands the firmware found nothing queued for (window 4): the host was late refilling
        out["marlin_window_fw_starved_pct"] = round(100.0 * starved["marlin_window"] / len(lines), 1)
        if "printcore" in best:
            out["printcore_lines_per_s"] = round(len(lines) / best["printcore"], 1)
            out["printcore_exact"] = exact["printcore"]
            out["printcore_host_cpu_us_per_line"] = round(1e6 * cpu["printcore"] / len(lines), 1)
            out["marlin_vs_printcore"] = round(best["printcore"] / best["marlin"], 2)
            out["marlin_window_vs_printcore"] = round(best["printcore"] / best["marlin_window"], 2)
            # no host can beat the firmware's 1 ms per command: the best ratio this peer allows
            out["marlin_ceiling_vs_printcore"] = round(best["printcore"] / (len(lines) * 0.001), 2)
        else:
            out["printcore_lines_per_s"] = peer_error

        # faults: a few thousand lines, short ok-timeout so dropped oks stay cheap
        fl = lines[: 1000 if quick else 3000]
        fw.set_faults(corrupt_rate=0.01, drop_ok_rate=0.01)
        for w, key in ((1, "marlin_faults"), (4, "marlin_window_faults")):
            dt, st = _ours(fw, fl, w, ok_timeout=0.05)
            lost, dup, order = _check(fl, fw.numbered())
            out[f"{key}_lines_lost"] = lost
            out[f"{key}_lines_duplicated"] = dup
            out[f"{key}_in_order"] = order
            out[f"{key}_resyncs"] = st["resyncs"]
            out[f"{key}_lines_per_s"] = round(len(fl) / dt, 1)
        c = fw.counts()
        out["marlin_faults_injected"] = f"{c['corrupted']} corrupted lines, {c['dropped_oks']} dropped oks"
    out.update(_events(quick))
    return out


def _first(said, prefix, after=0.0):
    return next((t for t, text in said if t >= after and text.startswith(prefix)), None)


def _events(quick: bool) -> dict:
    """The printer's own controls: milliseconds from the firmware's line to the host's reaction."""
    import asyncio
    import threading

    from ..control.ports import BedLimits
    from ..gcode.index import index_file
    from ..hosts.marlin.host import Streamer, index_segments

    out: dict[str, object] = {}
    ms = lambda a, b: None if a is None or b is None else round(1000.0 * (b - a), 1)  # noqa: E731
    hold_s = 6.0                                  # one layer turn longer than the 5 s keepalive
    with tempfile.TemporaryDirectory() as tmp, gzip.open(DATA / "bellow_0.3.gcode.gz", "rb") as f:
        path = os.path.join(tmp, "bellow.gcode")
        with open(path, "wb") as g:
            g.write(f.read())
        segs = index_segments(index_file(path))[:7]
        fw = FakeFirmware(delay=0.001, heat_rate=5000.0, busy_interval=0.5, planner=3)
        fw.start()
        try:
            link = MarlinLink(fw.path, window=4, ok_timeout=2.0).open()
            st = Streamer(link, path, segs, bed=BedLimits(0, 0, 250, 210, 210))
            marks: dict[str, float] = {}

            def owner():                     # the owner at the printer: look, then resume / continue
                wait = lambda cond: [threading.Event().wait(0.005) for _ in iter(lambda: cond(), True)]  # noqa: E731
                wait(lambda: fw.paused)
                threading.Event().wait(0.3)
                marks["resume"] = time.monotonic()
                fw.lcd_resume()
                wait(lambda: link.user_wait_since is not None)
                threading.Event().wait(0.5)
                fw.user_continue()
                wait(lambda: fw.stopped)
                threading.Event().wait(0.5)
                marks["recover"] = time.monotonic()
                fw.lcd_resume()

            async def turn(seg):
                if seg.layer == 4:
                    marks["turn"] = time.monotonic()
                    await asyncio.sleep(hold_s)
                    marks["turn_end"] = time.monotonic()
                    fw.after(300, fw.lcd_stop)

            st.on_layer = turn
            fw.after(250, fw.lcd_pause)
            fw.after(700, fw.lcd_filament_change)
            fw.faults.thermal_at = 1100
            t = threading.Thread(target=owner, daemon=True)
            t.start()
            with link:
                outcome = asyncio.run(st.run())
            t.join(5)
            said, rx = fw.said, fw.rx
            ev = {k: t_ for t_, k, _ in reversed(link.events)}          # first time of each kind
            t_pause = _first(said, fw.action_prefix + "pause")
            t_m601 = next((t_ for t_, n, c in rx if c == "M601"), None)
            out["marlin_event_pause_to_m601_ms"] = ms(t_pause, t_m601)
            t_paused = _first(said, fw.action_prefix + "paused")
            out["marlin_event_paused_to_hold_ms"] = ms(t_paused, ev.get("paused"))
            out["marlin_event_paused_lines_after"] = sum(1 for t_, n, c in rx if n is not None and t_paused and t_paused < t_ < marks.get("resume", 0))
            t_resumed = _first(said, fw.action_prefix + "resumed")
            out["marlin_event_resumed_to_first_line_ms"] = ms(t_resumed, next((t_ for t_, n, c in rx if n is not None and t_resumed and t_ > t_resumed), None))
            t_user = _first(said, "echo:busy: paused for user")
            out["marlin_event_m600_to_shown_ms"] = ms(t_user, ev.get("user_wait"))
            t_sup = _first(said, fw.thermal_text)
            out["marlin_event_supervision_to_hold_ms"] = ms(t_sup, ev.get("supervision"))
            t_rec = _first(said, fw.action_prefix + "resumed", marks.get("recover", 0))
            out["marlin_event_recovered_to_first_line_ms"] = ms(t_rec, next((t_ for t_, n, c in rx if n is not None and t_rec and t_ > t_rec), None))
            gaps, last = [], None
            for t_, n, c in rx:
                if c[:1] == "G" and marks.get("turn", 1e18) - 1 <= t_ <= marks.get("turn_end", 0) + 1:
                    if last is not None:
                        gaps.append(t_ - last)
                    last = t_
            out["marlin_event_hold_longest_g_gap_s"] = round(max(gaps), 2) if gaps else None
            out["marlin_event_hold_keepalives"] = st.keepalives
            t_cancel = _first(said, fw.action_prefix + "cancel")
            out["marlin_event_cancel_to_stop_ms"] = ms(t_cancel, ev.get("cancel"))
            out["marlin_event_cancel_lines_after"] = len(fw.after_cancel)
            out["marlin_event_outcome"] = outcome
        finally:
            fw.stop()
        fw = FakeFirmware(delay=0.001, heat_rate=5000.0, faults=Faults(kill_at=500))
        fw.start()
        try:
            link = MarlinLink(fw.path, window=4, ok_timeout=2.0).open()
            st = Streamer(link, path, segs[:3], bed=BedLimits(0, 0, 250, 210, 210))
            with link:
                asyncio.run(st.run())
            out["marlin_event_kill_to_stop_ms"] = ms(_first(fw.said, "Error:Printer halted"), link.fatal_at)
        finally:
            fw.stop()
    return out
