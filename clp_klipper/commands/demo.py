"""`clp demo`: the whole closed loop on the simulated printer and camera, no hardware.

The three bundled bellows files (the paper's actuator sliced at 0.1 / 0.2 / 0.3 mm)
are printed with the matching defect presets (good / medium / poor), each open loop
and closed loop on the same seed; the table compares them like the paper's result.
"""
from __future__ import annotations

import asyncio
import glob
import json
import os
import sys
import time

NAME = "demo"
HELP = "run the full closed loop on the built-in simulated printer and camera (no hardware needed)"

RUNS = (("good", "0.1"), ("medium", "0.2"), ("poor", "0.3"))
DEFAULT_DIR = "clp-demo-report"


def add_arguments(p):
    p.add_argument("--report", metavar="DIR", default=DEFAULT_DIR,
                   help=f"where to write the report folders (default: ./{DEFAULT_DIR})")
    p.add_argument("--seed", type=int, default=1, help="seed of the defect model (default: 1)")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.add_argument("--layers", type=int, default=None, metavar="N",
                   help="only the first N layers of each file (a quicker look)")



def _data_dir() -> str:
    return os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data")


def _clean(folder: str) -> None:
    """Remove what an earlier demo wrote here (only our own file names)."""
    for pat in ("L[0-9][0-9][0-9]*_*.jpg", "report.json", "report.html", "camera.yaml", "thumbs/*.jpg"):
        for f in glob.glob(os.path.join(folder, pat)):
            os.remove(f)


class Progress:
    def __init__(self, total: int, stream=sys.stderr):
        self.total, self.done, self.stream = total, 0, stream
        self.t0 = time.perf_counter()
        self.tty = stream.isatty()
        self._last = -1

    def step(self, n: int = 1) -> None:
        self.done += n
        pct = int(100 * self.done / max(1, self.total))
        if not self.tty and pct // 10 == self._last // 10:
            return
        self._last = pct
        width = 30
        fill = int(width * self.done / max(1, self.total))
        line = f"  [{'#' * fill}{'.' * (width - fill)}] {pct:3d} %  {self.done}/{self.total} layers  {time.perf_counter() - self.t0:5.1f} s"
        self.stream.write(("\r" if self.tty else "") + line + ("" if self.tty else "\n"))
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _policy():
    from ..control.policy import Policy
    return Policy.from_dict({"escalation": "notify", "frames": "all", "jpeg_quality": 70})


def _job(name: str, height: str, seed: int, layers_n: int | None, folder: str, queue=None) -> dict:
    """One setting: closed loop (report written) then open loop on the same seed. Runs in a worker process."""
    from ..hosts.sim import public, run_simulation
    from ..gcode.index import index_file

    pf = index_file(os.path.join(_data_dir(), f"bellow_{height}.gcode.gz"))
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


def _layer_counts(layers_n: int | None) -> dict:
    """Layers per bundled file, from the PrusaSlicer layer markers (cheap; no index needed here)."""
    import gzip
    out = {}
    for name, h in RUNS:
        with gzip.open(os.path.join(_data_dir(), f"bellow_{h}.gcode.gz"), "rb") as fh:
            n = fh.read().count(b"\n;LAYER_CHANGE")
        out[name] = min(n, layers_n) if layers_n else n
    return out


def run_all(report: str, seed: int, layers_n: int | None, progress: "Progress | None") -> dict:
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


def print_table(table: dict, out=sys.stdout) -> None:
    out.write("\n  setting  layers  defects left (open -> closed)  layers corrected  time added  inspection/layer\n")
    for name, t in table.items():
        left = f"{t['defects_open']:4d} -> {t['defects_closed']:<4d} (-{t['defects_reduction_pct']:.1f} %)"
        out.write(f"  {name:7s}  {t['layers']:6d}  {left:29s}  {t['corrected_layers_pct']:13.1f} %  "
                  f"{t['time_added_pct']:8.1f} %  {t['inspection_s_per_layer'] or 0:12.2f} s\n")
    out.write("  (the paper, on real prints: leak rate -75.5 / -82.4 / -97.5 %, 13.8-67.4 % of layers corrected, +8.3-40.4 % time)\n")


def run(args) -> int:
    t0 = time.perf_counter()
    report = os.path.abspath(args.report)
    os.makedirs(report, exist_ok=True)
    print("clp demo: the closed loop on a simulated printer and head camera (no hardware, nothing downloaded)")
    print("  the paper's bellows actuator, sliced at 0.1 / 0.2 / 0.3 mm = the good / medium / poor settings")
    total = sum(_layer_counts(args.layers).values())
    progress = Progress(total)
    results = run_all(report, args.seed, args.layers, progress)
    progress.close()
    table = figures(results)
    summary = {"seed": args.seed, "results": table, "wall_s": round(time.perf_counter() - t0, 1)}
    from ..control.report import write_json_atomic
    write_json_atomic(os.path.join(report, "summary.json"), summary)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print_table(table)
    print(f"\n  reports: {report}/{{good,medium,poor}}/report.json"
          + (" and report.html" if os.path.exists(os.path.join(report, "good", "report.html")) else "")
          + f"; figures: {report}/summary.json")
    print(f"  done in {summary['wall_s']} s")
    return 0
