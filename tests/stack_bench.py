"""Figures of the Klipper main path on the real stack (not a test: prints JSON).

    .venv/bin/python tests/stack_bench.py [--layers N] [--seed S]

Prints a short bellows file (the bundled 0.3 mm PrusaSlicer slice, first N
layers) through real Moonraker + real Klippy (file-output mode: M400/G4 and
moves return at once, so the times are the software's alone) with
`camera: sim`, and reports:

* per-layer hold time as the [clp_hold] extra measures it (CLP_HOLD from its
  start to its end: the call to the controller, retract and lift, the
  controller's blocks, the return), for clean and corrected layers, and as the
  component sees it (remote call -> release answered);
* Klippy's and Moonraker's CPU per hold: the same print run twice, inspection
  on and off, CPU seconds (/proc) of each process, difference per layer;
* polls of print_stats.state during the print that read `paused` (0: a clp
  hold is never a pause);
* the delay of a UI command sent during a hold (M117 through
  /printer/gcode/script: it waits for the hold), median and worst;
* /server/clp/status response time while a layer is held and while not
  (median / p95 / max), polled at ~20 Hz during the print;
* the peer: /server/info response time (Moonraker's own endpoint) in the same run.

    .venv/bin/python tests/stack_bench.py --memory [--before DIR] [--layers N]

Memory and the image worker's process boundary instead (each Moonraker's resident
size from /proc, sampled every 0.1 s):

* `moonraker_rss_mb_plain`: Moonraker with no [clp_klipper], Klippy ready;
* `moonraker_rss_mb_idle`, `moonraker_rss_mb_peak`: with the component, idle, and the
  highest sample while a `camera: sim` print of N layers runs (and its report is written);
  with `--before DIR` (an export of an earlier version of the package, e.g.
  `git archive 10b7178 | tar -x -C DIR`) the same again with that code, in the same run;
* `worker_rss_mb_peak`: the image worker's highest resident size during that print;
* `worker_overhead_ms`: per layer, the process boundary's cost (the layer call's own
  trip plus each Printer call's trip beyond the time the component took to serve it),
  median and max;
* `worker_4k`: a real image worker (the component's pool, outside the stack) through
  three layers of the bellows with a 3840x2160 `files:` camera (frames rendered with the
  paper-like camera model) and the printer answered by the bench: its resident size
  before and at its peak (VmHWM).

    .venv/bin/python tests/stack_bench.py --hold LABEL=DIR [--hold ...] [--rounds R] [--layers N]

The judged-layer hold instead (`hold_s` of each layer's entry: the extra's call seen ->
release answered), clean and corrected layers apart and together, median and best, for
this checkout and each export (`git archive REV clp_klipper | tar -x -C DIR`), printed in
turn R times, alternated, in the same run; this checkout's `hold_split_ms` medians (where
the hold's time went). `--hold -` alone: this checkout only.
"""
from __future__ import annotations

import argparse
import gzip
import json
import os
import re
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from stack import Stack, first_layers  # noqa: E402


def _pct(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def _ms(xs: list[float]) -> dict:
    return {"n": len(xs), "median_ms": round(1000 * statistics.median(xs), 2) if xs else None,
            "p95_ms": round(1000 * _pct(xs, 0.95), 2) if xs else None,
            "max_ms": round(1000 * max(xs), 2) if xs else None}


def run(layers: int = 10, seed: int = 3) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="clp-stack-bench-"))
    try:
        full = tmp / "bellow_0.3.gcode"
        with gzip.open(HERE.parent / "clp_klipper" / "data" / "bellow_0.3.gcode.gz", "rb") as src, open(full, "wb") as dst:
            shutil.copyfileobj(src, dst)
        src = first_layers(full, tmp / "bench.gcode", layers)
        opts = {"camera": "sim", "sim_preset": "poor", "sim_seed": seed}
        with Stack(tmp, clp_options=opts) as st:
            t = time.perf_counter()
            st.upload(src)
            upload_s = time.perf_counter() - t
            st.post("/server/clp/enable", enabled=False)
            cpu_off, _ = _print_cpu(st, src.name)
            st.post("/server/clp/enable", enabled=True)
            polls: list[tuple[float, bool, str]] = []
            ui: list[float] = []
            paused_polls = [0, 0]
            stop = threading.Event()

            def poll():
                i = 0
                while not stop.is_set():
                    path = "/server/clp/status" if i % 2 == 0 else "/server/info"
                    t0 = time.perf_counter()
                    r = st.get(path)
                    dt = time.perf_counter() - t0
                    holding = r.get("holding") is not None if path == "/server/clp/status" else bool(
                        st.get("/server/clp/status").get("holding"))
                    polls.append((dt, holding, path))
                    ps_state = st.query("print_stats")["print_stats"]["state"]
                    paused_polls[0] += 1
                    paused_polls[1] += ps_state == "paused"
                    if holding and i % 6 == 0:
                        t0 = time.perf_counter()
                        st.gcode("M117 clp-bench")
                        ui.append(time.perf_counter() - t0)
                    i += 1
                    time.sleep(0.05)

            th = threading.Thread(target=poll, daemon=True)
            t_print = time.perf_counter()
            th.start()
            cpu_on, state = _print_cpu(st, src.name)
            wall = time.perf_counter() - t_print
            stop.set()
            th.join(5)
            st.wait_until(lambda: not st.get("/server/clp/status")["print"]["active"], timeout=60, what="report closed")
            rep = st.get("/server/clp/report")
            recs = {l["index"]: l for l in rep["report"]["layers"]}
            log = st.get("/server/clp/status")
            holds = _hold_log(st)
            klippy_holds = _klippy_holds(st, layers)
        clean = [h["hold_s"] for h in holds if not recs.get(h["layer"], {}).get("corrected")]
        corrected = [h["hold_s"] for h in holds if recs.get(h["layer"], {}).get("corrected")]
        k_clean = [d for n, d in klippy_holds if not recs.get(n, {}).get("corrected")]
        k_corr = [d for n, d in klippy_holds if recs.get(n, {}).get("corrected")]
        return {
            "stack_state": state,
            "layers": layers,
            "corrected_layers": len(corrected),
            "clean_layers": len(clean),
            "extra_hold_clean_median_s": round(statistics.median(k_clean), 3) if k_clean else None,
            "extra_hold_clean_max_s": round(max(k_clean), 3) if k_clean else None,
            "extra_hold_corrected_median_s": round(statistics.median(k_corr), 3) if k_corr else None,
            "klippy_cpu_s_per_hold": round((cpu_on["klippy"] - cpu_off["klippy"]) / layers, 4),
            "moonraker_cpu_s_per_hold": round((cpu_on["moonraker"] - cpu_off["moonraker"]) / layers, 4),
            "klippy_cpu_s_per_layer_inspection_off": round(cpu_off["klippy"] / layers, 4),
            "moonraker_cpu_s_per_layer_inspection_off": round(cpu_off["moonraker"] / layers, 4),
            "print_stats_polls": paused_polls[0],
            "print_stats_polls_paused": paused_polls[1],
            "ui_command_during_hold": _ms(ui),
            "hold_clean_median_s": round(statistics.median(clean), 3) if clean else None,
            "hold_clean_max_s": round(max(clean), 3) if clean else None,
            "hold_corrected_median_s": round(statistics.median(corrected), 3) if corrected else None,
            "hold_corrected_max_s": round(max(corrected), 3) if corrected else None,
            "passes_per_corrected_layer": round(sum(recs[h["layer"]]["passes"] for h in holds if recs.get(h["layer"], {}).get("corrected")) / len(corrected), 2) if corrected else None,
            "clean_step_median_s": _steps([recs[h["layer"]] for h in holds if h["layer"] in recs and not recs[h["layer"]]["corrected"]]),
            "corrected_step_median_s": _steps([recs[h["layer"]] for h in holds if h["layer"] in recs and recs[h["layer"]]["corrected"]]),
            "print_wall_s": round(wall, 2),
            "upload_prepare_s": round(upload_s, 3),
            "status_during_hold": _ms([d for d, h, p in polls if h and p == "/server/clp/status"]),
            "status_outside_hold": _ms([d for d, h, p in polls if not h and p == "/server/clp/status"]),
            "peer_server_info_during_hold": _ms([d for d, h, p in polls if h and p == "/server/info"]),
            "last_layer": log.get("last_layer"),
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        f = fh.read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _print_cpu(st: Stack, name: str) -> tuple[dict, str]:
    """Print `name` once; the CPU seconds Klippy and Moonraker spent on it."""
    before = {"klippy": _cpu_s(st.klippy.pid), "moonraker": _cpu_s(st.moonraker.pid)}
    st.post("/printer/print/start", filename=name)
    state = st.wait_print_state("complete", "error", "cancelled", timeout=600)
    st.wait_until(lambda: not (st.get("/server/clp/status")["print"] or {}).get("active"), timeout=60, what="report closed")
    after = {"klippy": _cpu_s(st.klippy.pid), "moonraker": _cpu_s(st.moonraker.pid)}
    return {k: after[k] - before[k] for k in before}, state


def _klippy_holds(st: Stack, layers: int) -> list[tuple[int, float]]:
    """(layer, seconds) of each hold of the last print, as the extra logged it."""
    text = (st.data / "logs" / "klippy.log").read_text(errors="replace")
    out = [(int(m.group(1)), float(m.group(2))) for m in
           re.finditer(r"clp_hold: hold \d+ layer (\d+) released after ([0-9.]+) s", text)]
    return out[-layers:]


def _steps(layers: list[dict]) -> dict:
    """Median seconds per controller step (move, settle, capture, detect, correct) over `layers`."""
    keys = ("move", "settle", "capture", "detect", "correct")
    return {k: round(statistics.median([l["durations_s"][k] for l in layers]), 3) for k in keys} if layers else {}


def _hold_log(st: Stack) -> list[dict]:
    """Every layer's entry as the component logged it (hold_s: handshake seen -> release confirmed),
    from the report folder's moonraker.json."""
    d = st.data / "clp" / "reports" / st.get("/server/clp/status")["print"]["report"]
    return json.loads((d / "moonraker.json").read_text()).get("layers") or []


def _status_mb(pid: int, key: str = "VmRSS") -> float | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        return None
    return None


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as fh:
            return [int(p) for p in fh.read().split()]
    except OSError:
        return []


class _CodeStack(Stack):
    """The stack with Moonraker importing the package from `pythonpath` first (an earlier version)."""

    def __init__(self, *a, pythonpath: str | None = None, **kw):
        super().__init__(*a, **kw)
        self.pythonpath = pythonpath

    def start_moonraker(self) -> None:
        if not self.pythonpath:
            return super().start_moonraker()
        old = os.environ.get("PYTHONPATH")
        os.environ["PYTHONPATH"] = self.pythonpath
        try:
            mr = self.root / "moonraker" / "bin" / "moonraker"
            import subprocess
            self.moonraker = subprocess.Popen(
                [str(mr), "-d", str(self.data), "-l", str(self.data / "logs" / "moonraker.log")],
                stdout=subprocess.DEVNULL, stderr=open(self.data / "logs" / "moonraker.stderr", "wb"), env=dict(os.environ))
        finally:
            if old is None:
                os.environ.pop("PYTHONPATH", None)
            else:
                os.environ["PYTHONPATH"] = old


def _settled_rss(pid: int, wait_s: float = 3.0) -> float:
    time.sleep(wait_s)
    return round(_status_mb(pid) or 0.0, 1)


def _print_sampled(st: Stack, name: str) -> dict:
    """Print `name`; the peak resident sizes of Moonraker and of its children meanwhile."""
    peak = {"moonraker": 0.0, "worker": 0.0}
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            peak["moonraker"] = max(peak["moonraker"], _status_mb(st.moonraker.pid) or 0.0)
            for c in _children(st.moonraker.pid):
                peak["worker"] = max(peak["worker"], _status_mb(c) or 0.0)
            time.sleep(0.1)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    try:
        st.post("/printer/print/start", filename=name)
        state = st.wait_print_state("complete", "error", "cancelled", timeout=600)
        st.wait_until(lambda: not (st.get("/server/clp/status")["print"] or {}).get("active"), timeout=120,
                      what="report closed")
        time.sleep(1.0)
    finally:
        stop.set()
        th.join(5)
    return {"state": state, **{k: round(v, 1) for k, v in peak.items()}}


def memory(layers: int = 10, seed: int = 3, before: str | None = None) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="clp-stack-mem-"))
    out: dict = {"layers": layers}
    try:
        full = tmp / "bellow_0.3.gcode"
        with gzip.open(HERE.parent / "clp_klipper" / "data" / "bellow_0.3.gcode.gz", "rb") as src, open(full, "wb") as dst:
            shutil.copyfileobj(src, dst)
        src = first_layers(full, tmp / "bench.gcode", layers)
        with Stack(tmp / "plain", with_component=False) as st:
            out["moonraker_rss_mb_plain"] = _settled_rss(st.moonraker.pid)
        opts = {"camera": "sim", "sim_preset": "poor", "sim_seed": seed}
        for label, path in (("before", before), ("after", None)):
            if label == "before" and not before:
                continue
            with _CodeStack(tmp / label, clp_options=opts, pythonpath=path) as st:
                idle = _settled_rss(st.moonraker.pid)
                st.upload(src)
                res = _print_sampled(st, src.name)
                pr = st.get("/server/clp/status")["print"]   # a folder name now; a path before
                d = Path(pr["report_dir"]) if "report_dir" in pr else st.data / "clp" / "reports" / pr["report"]
                entries = json.loads((d / "moonraker.json").read_text()).get("layers") or []
                over = [float(e["worker_overhead_ms"]) for e in entries if e.get("worker_overhead_ms") is not None]
                calls = [int(e["worker_calls"]) for e in entries if e.get("worker_calls")]
                holds = [float(e["hold_s"]) for e in entries if e.get("judged")]
            out[label] = {"state": res["state"], "moonraker_rss_mb_idle": idle, "moonraker_rss_mb_peak": res["moonraker"],
                          "idle_over_plain_mb": round(idle - out["moonraker_rss_mb_plain"], 1),
                          "peak_over_plain_mb": round(res["moonraker"] - out["moonraker_rss_mb_plain"], 1),
                          "worker_rss_mb_peak": res["worker"] or None,
                          "hold_judged_median_s": round(statistics.median(holds), 3) if holds else None}
            if over:
                out[label]["worker_overhead_ms"] = {"median": round(statistics.median(over), 2), "max": round(max(over), 2),
                                                    "n": len(over), "calls_per_layer_median": statistics.median(calls)}
        out["worker_4k"] = worker_4k(tmp / "4k")
        out["rpc_round_trip_ms"] = rpc_round_trip()
        out["load_average_1min"] = round(os.getloadavg()[0], 2)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def holds(layers: int = 12, seed: int = 3, versions: list[str] | None = None, rounds: int = 2) -> dict:
    """The judged-layer hold as the component measures it (hold_s: the extra's call seen -> release
    answered), clean and corrected layers apart, for this checkout and each export in `versions`
    (label=DIR), printed in turn `rounds` times in the same run (alternated: the machine's load
    falls on each alike); this checkout's per-step split (hold_split_ms) as medians."""
    tmp = Path(tempfile.mkdtemp(prefix="clp-stack-hold-"))
    out: dict = {"layers": layers, "rounds": rounds, "load_average_1min_start": round(os.getloadavg()[0], 2)}
    try:
        full = tmp / "bellow_0.3.gcode"
        with gzip.open(HERE.parent / "clp_klipper" / "data" / "bellow_0.3.gcode.gz", "rb") as src, open(full, "wb") as dst:
            shutil.copyfileobj(src, dst)
        src = first_layers(full, tmp / "bench.gcode", layers)
        opts = {"camera": "sim", "sim_preset": "poor", "sim_seed": seed}
        code = [("this", None)] + [tuple(v.split("=", 1)) for v in (versions or [])]
        got: dict[str, dict[str, list]] = {label: {"clean": [], "corrected": [], "split": [], "csplit": []}
                                           for label, _ in code}
        for r in range(rounds):
            for label, path in (code if r % 2 == 0 else code[::-1]):
                with _CodeStack(tmp / f"{label}-{r}", clp_options=opts, pythonpath=path) as st:
                    st.upload(src)
                    _print_sampled(st, src.name)
                    pr = st.get("/server/clp/status")["print"]
                    d = Path(pr["report_dir"]) if "report_dir" in pr else st.data / "clp" / "reports" / pr["report"]
                    entries = json.loads((d / "moonraker.json").read_text()).get("layers") or []
                for e in entries:
                    if not e.get("judged"):
                        continue
                    got[label]["corrected" if e.get("corrected") else "clean"].append(float(e["hold_s"]))
                    if e.get("hold_split_ms"):
                        got[label]["csplit" if e.get("corrected") else "split"].append(e["hold_split_ms"])
        for label, g in got.items():
            g["judged"] = g["clean"] + g["corrected"]
            row = {k: {"n": len(g[k]), "median_s": round(statistics.median(g[k]), 3) if g[k] else None,
                       "best_s": round(min(g[k]), 3) if g[k] else None} for k in ("clean", "corrected", "judged")}
            for key, name in (("split", "clean_split_median_ms"), ("csplit", "corrected_split_median_ms")):
                if g.get(key):
                    keys = sorted({k for s in g[key] for k in s})
                    row[name] = {k: round(statistics.median([s.get(k, 0.0) for s in g[key]]), 2) for k in keys}
            out[label] = row
        out["load_average_1min_end"] = round(os.getloadavg()[0], 2)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def rpc_round_trip(n: int = 300) -> dict:
    """One call to a real image worker and its answer (a ping), as the pool makes it."""
    import asyncio

    from clp_klipper.hosts.moonraker.options import Options
    from clp_klipper.hosts.moonraker.pool import WorkerPool

    async def port(hold: int, op: str, args: dict):
        return None

    async def go() -> dict:
        pool = WorkerPool(Options(camera="sim"), port)
        try:
            await pool.call("ping")
            ts = []
            for _ in range(n):
                t = time.perf_counter()
                await pool.current.chan.call("ping", {})
                ts.append(time.perf_counter() - t)
            return _ms(ts)
        finally:
            await pool.stop()

    return asyncio.run(go())


def worker_4k(tmp: Path, layers: int = 3) -> dict:
    """A real image worker through `layers` layers with a 4K `files:` camera (see the module's text)."""
    import asyncio

    import cv2

    from clp_klipper.gcode.index import index_file
    from clp_klipper.gcode.moves import layer_moves
    from clp_klipper.hosts.moonraker.options import Options
    from clp_klipper.hosts.moonraker.pool import WorkerPool
    from clp_klipper.vision.camera import CameraModel
    from clp_klipper.vision.pose import capture_pose
    from clp_klipper.vision.render import render_layer
    from clp_klipper.gcode.prepare import prepare

    tmp.mkdir(parents=True, exist_ok=True)
    with gzip.open(HERE.parent / "clp_klipper" / "data" / "bellow_0.3.gcode.gz", "rb") as fh:
        data = fh.read()
    gfile = tmp / "bellow.gcode"
    gfile.write_bytes(prepare(data).data)
    pf = index_file(str(gfile))
    cam = CameraModel.example()
    cal = tmp / "camera.yaml"
    cam.save(cal)
    lay = pf.layers[layers]
    pose = capture_pose(lay.bbox, lay.z, cam)
    img, _ = render_layer(cam, pose, lay.z, layer_moves(pf, lay), height=lay.height, defects=3, seed=11)
    frames = tmp / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "f000.jpg"), img)
    for i in range(1, 12):
        os.link(frames / "f000.jpg", frames / f"f{i:03d}.jpg")
    shape = list(img.shape)
    del img
    pos = [0.0, 0.0, 0.0]

    async def port(hold: int, op: str, args: dict):
        if op == "state":
            return {"position": pos, "state": "held", "held_by_us": True, "hold_id": str(hold), "message": ""}
        if op == "bed_limits":
            return [0.0, 0.0, 250.0, 210.0, 210.0]
        if op == "excluded_objects":
            return []
        return None

    async def go() -> dict:
        opts = Options(camera=f"files:{frames}/*.jpg", calibration=str(cal), report_path=str(tmp / "reports"))
        pool = WorkerPool(opts, port)
        try:
            await pool.call("ping")
            pid = pool.current.pid
            base = _status_mb(pid)
            pool.register("b", lambda: {"opts": opts.to_dict(), "filename": "bellow.gcode", "path": str(gfile),
                                        "report_dir": str(tmp / "reports" / "b"), "moonraker_url": "http://127.0.0.1:1",
                                        "rejoined": None, "enabled": True})
            opened = await pool.open("b")
            opened_mb = _status_mb(pid)
            recs = []
            for n in range(1, layers + 1):
                z = float(pf.layers[n - 1].z)
                res = await pool.call("layer", deadline=120.0, sid="b", hold=n, layer=n, z=z)
                recs.append((res.get("record") or {}))
            return {"frame": shape, "worker_rss_mb_started": round(base or 0, 1),
                    "worker_rss_mb_session_open": round(opened_mb or 0, 1),
                    "worker_rss_mb_after_layers": round(_status_mb(pid) or 0, 1),
                    "worker_rss_mb_peak": round(_status_mb(pid, "VmHWM") or 0, 1),
                    "open_error": opened.get("error"),
                    "layers_judged": sum(1 for r in recs if r.get("judged")),
                    "layer_errors": [r.get("error") for r in recs if r.get("error")][:3]}
        finally:
            await pool.stop()

    return asyncio.run(go())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--layers", type=int, default=10)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--memory", action="store_true", help="memory and process-boundary figures instead")
    ap.add_argument("--before", metavar="DIR", help="with --memory: the same figures for the package in DIR")
    ap.add_argument("--hold", action="append", metavar="LABEL=DIR",
                    help="the judged-layer hold of this checkout against the package in DIR (repeatable)")
    ap.add_argument("--rounds", type=int, default=2, help="with --hold: prints of each version, alternated")
    a = ap.parse_args()
    if a.hold:
        print(json.dumps(holds(a.layers, a.seed, [v for v in a.hold if v != "-"], a.rounds), indent=1))
        return 0
    if a.memory:
        print(json.dumps(memory(a.layers, a.seed, a.before), indent=1))
        return 0
    print(json.dumps(run(a.layers, a.seed), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
