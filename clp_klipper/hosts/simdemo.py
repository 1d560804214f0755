"""The demo's runs on the simulated printer and camera (the engine of `clp demo` and of
`clp bench --only control`): the three bundled bellows files (the paper's actuator sliced
at 0.1 / 0.2 / 0.3 mm) with the matching defect presets (good / medium / poor), each
closed loop (report written) and open loop on the same seed, in worker processes.
"""
from __future__ import annotations

import asyncio
import glob
import os

RUNS = (("good", "0.1"), ("medium", "0.2"), ("poor", "0.3"))


def data_dir() -> str:
    """The package's bundled files (clp_klipper/data)."""
    return os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data")


def _clean(folder: str) -> None:
    """Remove what an earlier demo wrote here (only our own file names)."""
    for pat in ("L[0-9][0-9][0-9]*_*.jpg", "report.json", "report.html", "camera.yaml", "thumbs/*.jpg"):
        for f in glob.glob(os.path.join(folder, pat)):
            os.remove(f)


def _policy():
    from ..control.policy import Policy
    return Policy.from_dict({"escalation": "notify", "frames": "all", "jpeg_quality": 70})


def _job(name: str, height: str, seed: int, layers_n: int | None, folder: str, queue=None) -> dict:
    """One setting: closed loop (report written) then open loop on the same seed. Runs in a worker process."""
    from ..hosts.sim import public, run_simulation
    from ..gcode.index import index_file

    pf = index_file(os.path.join(data_dir(), f"bellow_{height}.gcode.gz"))
    layers = list(range(1, min(layers_n, len(pf.layers)) + 1)) if layers_n else None
    os.makedirs(folder, exist_ok=True)
    _clean(folder)
    src = f"bellow_{height}.gcode"

    def tick(n, rec):
        if queue is not None:
            queue.put(1)

    async def both():
        closed = await run_simulation(pf, preset_name=name, seed=seed, mode="closed", policy=_policy(), report_dir=folder,
                                      layers=layers, source_name=src, on_layer=tick)
        opened = await run_simulation(pf, preset_name=name, seed=seed, mode="open", layers=layers, source_name=src)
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


def run_all(report: str, seed: int, layers_n: int | None, progress: "object | None") -> dict:
    """The three settings in worker processes (the machine's cores), progress from a queue."""
    import multiprocessing as mp
    import queue as _queue
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    workers = max(1, min(len(RUNS), os.cpu_count() or 1))
    with ctx.Manager() as mgr:
        q = mgr.Queue()
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futs = {name: pool.submit(_job, name, h, seed, layers_n, os.path.join(report, name), q) for name, h in RUNS}
            pending = set(futs.values())
            while pending:
                try:
                    q.get(timeout=0.25)
                    if progress:
                        progress.step()
                except _queue.Empty:
                    pass
                pending = {f for f in pending if not f.done()}
            while True:  # the last ticks
                try:
                    q.get_nowait()
                    if progress:
                        progress.step()
                except _queue.Empty:
                    break
            return {name: f.result() for name, f in futs.items()}


def figures(results: dict) -> dict:
    table = {}
    for name, r in results.items():
        o, c = r["open"], r["closed"]
        red = 100.0 * (o["defects_remaining"] - c["defects_remaining"]) / o["defects_remaining"] if o["defects_remaining"] else 0.0
        table[name] = {
            "layers": c["layers"],
            "defects_open": o["defects_remaining"],
            "defects_closed": c["defects_remaining"],
            "defects_reduction_pct": round(red, 1),
            "corrected_layers_pct": c["corrected_layers_pct"],
            "time_added_pct": c["time_overhead_pct"],
            "inspection_s_per_layer": c["inspection_s_per_layer"],
            "not_judged": c["not_judged"],
            "report": c["report_dir"],
        }
    return table
