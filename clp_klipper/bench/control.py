"""Controller figures: inspection time per layer on the simulator's motion and settle model
(against the paper's code: a 3 s sleep plus a still-frame wait, in the same simulator), the
controller's own time per layer (moves and detection excluded), the demo's open/closed
table for the three presets, and what each correction mode costs on them (`corr_*`):
inspection only (shadow) against whole-layer, local and auto correction, same seed."""
from __future__ import annotations

import asyncio
import os
import shutil
import tempfile
import time

import numpy as np

NAME = "control"

# The paper's capture: `time.sleep(3)` after the move, then waiting for a still frame (~1 s).
PAPER_SETTLE_S = 4.0


def _inspection(pf, settle_s: float, layers, wipe=None) -> tuple[float, list, dict]:
    from ..control.policy import Policy
    from ..hosts.sim import run_simulation

    pol = Policy.from_dict({"settle_s": settle_s, "shadow": True})   # inspection only: corrections would dominate
    res = asyncio.run(run_simulation(pf, preset_name="medium", seed=1, mode="shadow", policy=pol, layers=layers, wipe=wipe))
    return res["inspection_s_per_layer"], res["_objects"]["records"], res


def _wipe_figures(prefix: str, res: dict) -> dict:
    """Per clean layer of one run: the inspection's parts, the wipe's, and the whole time the layer adds."""
    recs = [r for r in res["_objects"]["records"] if r.judged and not r.would_correct]
    w = res["wipe"] or {}
    d = {k: float(np.mean([r.durations_s.get(k, 0.0) for r in recs])) if recs else 0.0
         for k in ("move", "wipe_travel", "settle", "capture", "detect")}
    out = {f"{prefix}_inspection_s_per_layer": round(d["move"] + d["settle"] + d["capture"] + d["detect"], 4)}
    out.update({f"{prefix}_{k}_s": round(v, 4) for k, v in d.items()})
    out.update({f"{prefix}_wipe_travel_after_s": w.get("travel_s_per_layer"), f"{prefix}_wipe_stroke_s": w.get("stroke_s_per_layer"),
                f"{prefix}_next_travel_delta_s": w.get("next_travel_s_per_layer"),
                f"{prefix}_added_s_per_layer": w.get("added_s_per_layer"),
                f"{prefix}_captured_at_wipe_layers": w.get("captured_at_wipe_layers"), f"{prefix}_layers": len(recs),
                f"{prefix}_placement": w.get("placement")})
    return out


CORR_MODES = ("shadow", "whole", "local", "auto")


def _corr_job(name: str, height: str, seed: int, layers_n: int | None, mode: str) -> dict:
    """One preset, one correction mode, on the simulator (a worker process)."""
    from ..control.policy import Policy
    from ..gcode.index import index_file
    from ..hosts import simdemo as demo
    from ..hosts.sim import run_simulation

    pf = index_file(os.path.join(demo.data_dir(), f"bellow_{height}.gcode.gz"))
    layers = list(range(1, min(layers_n, len(pf.layers)) + 1)) if layers_n else None
    over = {"shadow": True} if mode == "shadow" else {"correction": mode}
    pol = Policy.from_dict({"escalation": "notify", "frames": "none", **over})
    r = asyncio.run(run_simulation(pf, preset_name=name, seed=seed, mode="shadow" if mode == "shadow" else "closed",
                                   policy=pol, layers=layers))
    recs = r["_objects"]["records"]
    cs = [c for x in recs for c in x.corrections]
    return {"time_added_pct": r["time_overhead_pct"], "defects_left": r["defects_remaining"],
            "correct_s": round(sum(x.durations_s["correct"] for x in recs), 1), "passes": r["passes"],
            "local_passes": sum(1 for c in cs if c["mode"] == "local"),
            "reinspect_skipped": sum(1 for c in cs if str(c.get("reinspect", "")).startswith("skipped")),
            "violations": r["violations"]}


def corrections(seed: int = 1, layers_n: int | None = None) -> dict:
    """`corr_<preset>_<mode>_*`: time added, defects left; correction time = time added less the
    inspection-only run's (shadow); local's and auto's correction time as a share of whole's."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from ..hosts import simdemo as demo

    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=max(1, min(4, os.cpu_count() or 1)), mp_context=ctx) as pool:
        futs = {(name, mode): pool.submit(_corr_job, name, h, seed, layers_n, mode) for name, h in demo.RUNS for mode in CORR_MODES}
        res = {k: f.result() for k, f in futs.items()}
    out: dict = {}
    for name, _ in demo.RUNS:
        insp = res[(name, "shadow")]["time_added_pct"]
        out[f"corr_{name}_inspection_only_pct"] = insp
        out[f"corr_{name}_defects_left_uncorrected"] = res[(name, "shadow")]["defects_left"]
        for mode in CORR_MODES[1:]:
            r = res[(name, mode)]
            for k, v in r.items():
                out[f"corr_{name}_{mode}_{k}"] = v
            out[f"corr_{name}_{mode}_correction_pct"] = round(r["time_added_pct"] - insp, 2)
        whole = out[f"corr_{name}_whole_correction_pct"]
        for mode in ("local", "auto"):
            out[f"corr_{name}_{mode}_vs_whole"] = round(out[f"corr_{name}_{mode}_correction_pct"] / whole, 3) if whole > 0 else None
    return out


def run(quick: bool = False) -> dict:
    from ..gcode.index import index_file
    from ..hosts import simdemo as demo

    out: dict = {}
    pf = index_file(os.path.join(demo.data_dir(), "bellow_0.2.gcode.gz"))
    span = list(range(10, 18 if quick else 40))
    ours, recs, _ = _inspection(pf, 0.2, span)
    paper, _, _ = _inspection(pf, PAPER_SETTLE_S, span)
    # The wipe tower in the same run: placed beside the part (capture pose elsewhere, there and
    # back, then the wipe's own travel) against placed so the capture pose is its stroke's start.
    for prefix, how in (("wipe_beside", "beside"), ("wipe_at_capture", "capture")):
        out.update(_wipe_figures(prefix, _inspection(pf, 0.2, span, wipe=how)[2]))
    a, b = out.get("wipe_beside_added_s_per_layer"), out.get("wipe_at_capture_added_s_per_layer")
    out["wipe_at_capture_saves_s_per_layer"] = round(a - b, 4) if a is not None and b is not None else None
    ms = np.array([r.controller_ms for r in recs[1:]])   # the first layer pays the lazy imports: reported apart
    d = {k: float(np.mean([r.durations_s[k] for r in recs])) for k in ("move", "settle", "capture", "detect")}
    out.update({
        "inspection_s_per_layer": ours,
        "inspection_move_s": round(d["move"], 3),
        "inspection_settle_s": round(d["settle"], 3),
        "inspection_capture_s": round(d["capture"], 3),
        "inspection_detect_s": round(d["detect"], 4),
        "paper_inspection_s_per_layer": paper,
        "inspection_speedup_vs_paper": round(paper / ours, 2) if ours else None,
        "controller_overhead_ms": round(float(ms.mean()), 3),
        "controller_overhead_ms_p95": round(float(np.percentile(ms, 95)), 3),
        "controller_overhead_first_layer_ms": round(recs[0].controller_ms, 3),
        "layers_timed": len(recs),
    })
    tmp = tempfile.mkdtemp(prefix="clp-bench-demo-")
    try:
        t0 = time.perf_counter()
        results = demo.run_all(tmp, seed=1, layers_n=30 if quick else None, progress=None)
        out["demo_wall_s"] = round(time.perf_counter() - t0, 1)
        out["demo_layers"] = "first 30 per file" if quick else "all"
        for name, t in demo.figures(results).items():
            out[f"demo_{name}_defects_open"] = t["defects_open"]
            out[f"demo_{name}_defects_closed"] = t["defects_closed"]
            out[f"demo_{name}_defects_reduction_pct"] = t["defects_reduction_pct"]
            out[f"demo_{name}_corrected_layers_pct"] = t["corrected_layers_pct"]
            out[f"demo_{name}_time_added_pct"] = t["time_added_pct"]
        out["demo_folder_mb"] = round(sum(os.path.getsize(os.path.join(dp, f)) for dp, _, fs in os.walk(tmp) for f in fs) / 1e6, 1)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    t0 = time.perf_counter()
    out.update(corrections(seed=1, layers_n=30 if quick else None))
    out["corr_wall_s"] = round(time.perf_counter() - t0, 1)
    return out
