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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--layers", type=int, default=10)
    ap.add_argument("--seed", type=int, default=3)
    a = ap.parse_args()
    print(json.dumps(run(a.layers, a.seed), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
