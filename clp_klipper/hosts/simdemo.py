"""The demo's runs on the simulated printer and camera (the engine of `clp demo` and of
`clp bench --only control`): the three bundled bellows files (the paper's actuator sliced
at 0.1 / 0.2 / 0.3 mm) with the matching defect presets (good / medium / poor), each
closed loop (report written) and open loop on the same seed, in worker processes.

The workers are plain spawned processes, each with a one-way pipe back (progress ticks,
then the result). Nothing here creates a named semaphore (a process pool's queues and a
Manager do): a demo that is killed leaves nothing for multiprocessing's resource tracker to
warn about, and a worker whose demo has gone stops at its next tick instead of waiting forever.
"""
from __future__ import annotations

import asyncio
import contextlib
import glob
import os
import signal
import sys
import threading
import traceback

RUNS = (("good", "0.1"), ("medium", "0.2"), ("poor", "0.3"))


def data_dir() -> str:
    """The package's bundled files (clp_klipper/data)."""
    return os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data")


def _clean(folder: str) -> None:
    """Remove what an earlier demo wrote here (only our own file names)."""
    for pat in ("L[0-9][0-9][0-9]*_*.jpg", "report.json", "report.html", "camera.yaml", "thumbs/*.jpg", "annotated/*.jpg"):
        for f in glob.glob(os.path.join(folder, pat)):
            os.remove(f)


def _policy():
    from ..control.policy import Policy
    return Policy.from_dict({"escalation": "notify", "frames": "all", "jpeg_quality": 70})


def _job(name: str, height: str, seed: int, layers_n: int | None, folder: str, conn=None) -> dict:
    """One setting: closed loop (report written) then open loop on the same seed. Runs in a worker process."""
    from ..hosts.sim import public, run_simulation
    from ..gcode.index import index_file

    pf = index_file(os.path.join(data_dir(), f"bellow_{height}.gcode.gz"))
    layers = list(range(1, min(layers_n, len(pf.layers)) + 1)) if layers_n else None
    os.makedirs(folder, exist_ok=True)
    _clean(folder)
    src = f"bellow_{height}.gcode"

    def tick(n, rec):
        if conn is not None:
            conn.send(("tick",))    # BrokenPipeError once the demo has gone: this worker stops

    async def both():
        # Open loop first (quick, no camera): its truth goes into the closed loop's report.json.
        opened = await run_simulation(pf, preset_name=name, seed=seed, mode="open", layers=layers, source_name=src)
        closed = await run_simulation(pf, preset_name=name, seed=seed, mode="closed", policy=_policy(), report_dir=folder,
                                      layers=layers, source_name=src, on_layer=tick,
                                      truth_extra={"open_loop_defects_left_in_part": opened["defects_remaining"]})
        return {"open": public(opened), "closed": public(closed)}
    return asyncio.run(both())


def layer_counts(layers_n: int | None) -> dict:
    """Layers per bundled file, from the PrusaSlicer layer markers (cheap; no index needed here)."""
    import gzip
    out = {}
    for name, h in RUNS:
        with gzip.open(os.path.join(data_dir(), f"bellow_{h}.gcode.gz"), "rb") as fh:
            n = fh.read().count(b"\n;LAYER_CHANGE")
        out[name] = min(n, layers_n) if layers_n else n
    return out


def _worker(conn, name: str, height: str, seed: int, layers_n: int | None, folder: str) -> None:
    """A spawned process: one setting, its progress and result sent back over `conn`."""
    try:
        conn.send(("done", _job(name, height, seed, layers_n, folder, conn)))
    except (BrokenPipeError, KeyboardInterrupt):
        pass                # the demo was stopped: nothing to say
    except BaseException as exc:  # noqa: BLE001 - whatever went wrong goes back as text
        traceback.print_exc(file=sys.stderr)
        with contextlib.suppress(OSError):
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


@contextlib.contextmanager
def _stop_on_term():
    """SIGTERM / SIGHUP end the demo as Ctrl-C does (the workers are stopped on the way out),
    instead of killing it with its workers left behind."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    # Only where the default (dying on the spot) applies: a demo under nohup keeps ignoring SIGHUP.
    old = {sig: signal.signal(sig, stop) for sig in (signal.SIGTERM, signal.SIGHUP)
           if signal.getsignal(sig) == signal.SIG_DFL}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def run_all(report: str, seed: int, layers_n: int | None, progress: "object | None") -> dict:
    """The three settings in worker processes (the machine's cores), progress over their pipes."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    from ..errors import ClpError

    ctx = mp.get_context("spawn")
    workers = max(1, min(len(RUNS), os.cpu_count() or 1))
    todo = list(RUNS)
    running: dict = {}           # read end -> (name, process)
    results: dict = {}
    errors: dict = {}
    with _stop_on_term():
        try:
            while todo or running:
                while todo and len(running) < workers:
                    name, h = todo.pop(0)
                    r, w = ctx.Pipe(duplex=False)
                    p = ctx.Process(target=_worker, args=(w, name, h, seed, layers_n, os.path.join(report, name)),
                                    name=f"clp-demo-{name}")
                    p.start()
                    w.close()    # the worker holds the only write end: its end is our EOF
                    running[r] = (name, p)
                for r in wait(list(running), timeout=1.0):
                    name, p = running[r]
                    try:
                        msg = r.recv()
                    except EOFError:
                        p.join()
                        msg = ("error", f"the worker ended without a result (exit code {p.exitcode})")
                    if msg[0] == "tick":
                        if progress:
                            progress.step()
                        continue
                    if msg[0] == "done":
                        results[name] = msg[1]
                    else:
                        errors[name] = msg[1]
                    r.close()
                    p.join()
                    del running[r]
        finally:
            for r, (name, p) in running.items():     # stopped early (Ctrl-C, SIGTERM, an error)
                p.terminate()
            for r, (name, p) in running.items():
                p.join(5)
                if p.is_alive():
                    p.kill()
                    p.join()
                r.close()
    if errors:
        raise ClpError("; ".join(f"{name}: {msg}" for name, msg in errors.items()))
    return {name: results[name] for name, _ in RUNS}


def figures(results: dict) -> dict:
    """The demo's table. Two measures, named apart everywhere (CLI, index.html, report pages):
    `defects_open` / `defects_closed` are defects left in the part (the simulation's truth, each
    hole or gap one); `camera_found` / `camera_still_seen` are the camera's tallies at each
    layer's first and last photo (a gap weighs by its length, as in the decision)."""
    table = {}
    for name, r in results.items():
        o, c = r["open"], r["closed"]
        red = 100.0 * (o["defects_remaining"] - c["defects_remaining"]) / o["defects_remaining"] if o["defects_remaining"] else 0.0
        table[name] = {
            "layers": c["layers"],
            "defects_open": o["defects_remaining"],
            "defects_closed": c["defects_remaining"],
            "defects_reduction_pct": round(red, 1),
            "camera_found": c["defects_detected"],             # the camera's tallies (report page: found at
            "camera_still_seen": c["defects_remaining_detected"],  # first inspection / still seen after correction)
            "corrected_layers_pct": c["corrected_layers_pct"],
            "time_added_pct": c["time_overhead_pct"],
            "inspection_s_per_layer": c["inspection_s_per_layer"],
            "not_judged": c["not_judged"],
            "report": c["report_dir"],
        }
    return table
