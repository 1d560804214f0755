"""Figures of the Klipper main path on the real stack (not a test: prints JSON).

    .venv/bin/python tests/stack_bench.py [--layers N] [--seed S]

Prints a short bellows file (the bundled 0.3 mm PrusaSlicer slice, first N
layers) through real Moonraker + real Klippy (file-output mode: M400/G4 and
moves return at once, so the times are the software's alone) with
`camera: sim`, and reports:

* per-layer hold time, from the component seeing the handshake to the release
  confirmed, for clean and for corrected layers (median / max);
* Klipper's own paused time per layer (print_stats total - print duration),
  which also includes the status batching before the component sees the hold;
* /server/clp/status response time while a layer is held and while not
  (median / p95 / max), polled at ~20 Hz during the print;
* the peer: /server/info response time (Moonraker's own endpoint) in the same run.
"""
from __future__ import annotations

import argparse
import gzip
import json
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
        opts = {"camera": "sim", "sim_preset": "poor", "sim_seed": seed, "watchdog_timeout": 60}
        with Stack(tmp, clp_options=opts) as st:
            t = time.perf_counter()
            st.upload(src)
            upload_s = time.perf_counter() - t
            polls: list[tuple[float, bool, str]] = []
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
                    i += 1
                    time.sleep(0.05)

            th = threading.Thread(target=poll, daemon=True)
            t_print = time.perf_counter()
            st.post("/printer/print/start", filename=src.name)
            th.start()
            state = st.wait_print_state("complete", "error", "cancelled", timeout=600)
            wall = time.perf_counter() - t_print
            stop.set()
            th.join(5)
            ps = st.query("print_stats")["print_stats"]
            st.wait_until(lambda: not st.get("/server/clp/status")["print"]["active"], timeout=60, what="report closed")
            rep = st.get("/server/clp/report")
            recs = {l["index"]: l for l in rep["report"]["layers"]}
            log = st.get("/server/clp/status")
            holds = _hold_log(st)
        clean = [h["hold_s"] for h in holds if not recs.get(h["layer"], {}).get("corrected")]
        corrected = [h["hold_s"] for h in holds if recs.get(h["layer"], {}).get("corrected")]
        paused = float(ps["total_duration"]) - float(ps["print_duration"])
        return {
            "stack_state": state,
            "layers": layers,
            "corrected_layers": len(corrected),
            "clean_layers": len(clean),
            "hold_clean_median_s": round(statistics.median(clean), 3) if clean else None,
            "hold_clean_max_s": round(max(clean), 3) if clean else None,
            "hold_corrected_median_s": round(statistics.median(corrected), 3) if corrected else None,
            "hold_corrected_max_s": round(max(corrected), 3) if corrected else None,
            "passes_per_corrected_layer": round(sum(recs[h["layer"]]["passes"] for h in holds if recs.get(h["layer"], {}).get("corrected")) / len(corrected), 2) if corrected else None,
            "clean_step_median_s": _steps([recs[h["layer"]] for h in holds if h["layer"] in recs and not recs[h["layer"]]["corrected"]]),
            "corrected_step_median_s": _steps([recs[h["layer"]] for h in holds if h["layer"] in recs and recs[h["layer"]]["corrected"]]),
            "klipper_paused_s_per_layer": round(paused / layers, 3),
            "print_wall_s": round(wall, 2),
            "upload_prepare_s": round(upload_s, 3),
            "status_during_hold": _ms([d for d, h, p in polls if h and p == "/server/clp/status"]),
            "status_outside_hold": _ms([d for d, h, p in polls if not h and p == "/server/clp/status"]),
            "peer_server_info_during_hold": _ms([d for d, h, p in polls if h and p == "/server/info"]),
            "last_layer": log.get("last_layer"),
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _steps(layers: list[dict]) -> dict:
    """Median seconds per controller step (move, settle, capture, detect, correct) over `layers`."""
    keys = ("move", "settle", "capture", "detect", "correct")
    return {k: round(statistics.median([l["durations_s"][k] for l in layers]), 3) for k in keys} if layers else {}


def _hold_log(st: Stack) -> list[dict]:
    """Every layer's entry as the component logged it (hold_s: handshake seen -> release confirmed),
    from the report folder's moonraker.json."""
    d = Path(st.get("/server/clp/status")["print"]["report_dir"])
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
