"""Marlin host throughput against Printrun's printcore, on one file and one simulated firmware.

The simulated firmware (its own process, behind a real pty) takes 1 ms per command
and has no baud limit, so lines/s measure the host. Three runs on the same lines:
this host one line in flight, this host with a window of 4 (Marlin's BUFSIZE), and
printcore (PyPI Printrun, the host the paper used; it polls for each `ok` in 1 ms
sleeps). Every run is checked on the firmware side: each line exactly once, in order.
Then two fault runs (1 % of lines corrupted, 1 % of oks dropped) count lines lost
and duplicated (target: zero).
"""
from __future__ import annotations

import collections
import gzip
import os
import tempfile
import time
from pathlib import Path

from ..hosts.marlin.fakefw import FirmwareProcess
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
    return out
