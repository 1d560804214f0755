"""EXCLUDE_OBJECT during a print on the real stack (real Klippy with [exclude_object]
and [gcode_arcs], real Moonraker, the [clp_klipper] component, `camera: sim`).

The file is a real SuperSlicer print of four objects (corpus superslicer2356_cancel,
its first layers) with its object labels written as Klipper's EXCLUDE_OBJECT_DEFINE /
_START / _END (what a slicer's "firmware-specific" labels or Moonraker's object
processing give Klipper; names lower case as slicers write them, Klipper upper-cases
them). One object is excluded while layer 2 is held. From layer 3 on it is left out:
no defect is counted on it (the simulated camera still shows it with defects: it
renders the file, not what Klipper skipped) and no ironing move goes over it (what
Klipper's extruder did during each hold, `printer.clp_hold.extruded`, is what the
ironing passes extrude with that object left out).
"""
from __future__ import annotations

import re

import numpy as np
import pytest

from stack import Stack

pytestmark = pytest.mark.stack

LAYERS = 5
EXCLUDE = "cube_1_id_0_copy_0"


def klipper_labels(src_text: str, layers: int) -> str:
    """First `layers` layers with `; printing object X` labels as EXCLUDE_OBJECT_* lines."""
    def name(label: str) -> str:
        return re.sub(r"[^A-Za-z0-9_]+", "_", label.strip()).strip("_")

    lines, out, seen, n = src_text.splitlines(keepends=True), [], [], 0
    for line in lines:
        if line.startswith(";LAYER_CHANGE"):
            n += 1
            if n > layers:
                break
        if line.startswith("; printing object "):
            nm = name(line[len("; printing object "):])
            if nm not in seen:
                seen.append(nm)
            out.append(f"EXCLUDE_OBJECT_START NAME={nm}\n")
        elif line.startswith("; stop printing object "):
            out.append(f"EXCLUDE_OBJECT_END NAME={name(line[len('; stop printing object '):])}\n")
        elif line.startswith("; INIT "):
            continue
        else:
            out.append(line)
    head = "".join(f"EXCLUDE_OBJECT_DEFINE NAME={nm}\n" for nm in seen)
    out += ["G1 E-0.8 F2100\n", "G91\n", "G1 Z5 F600\n", "G90\n", "M104 S0\n", "M140 S0\n", "M84\n"]
    return head + "".join(out)


def _bbox(pf, layer: int, name: str):
    pts = np.vstack([lp.points[:, :2] for lp in pf.layers[layer - 1].loops
                     if re.sub(r"[^A-Za-z0-9_]+", "_", str(lp.object)).strip("_").lower() == name])
    return pts[:, 0].min(), pts[:, 1].min(), pts[:, 0].max(), pts[:, 1].max()


def test_excluded_object_left_out_of_detection_and_ironing(tmp_path, corpus):
    from clp_klipper.gcode.index import index_file
    from clp_klipper.gcode.iron import iron_pass

    src = tmp_path / "objects.gcode"
    src.write_text(klipper_labels(corpus("superslicer2356_cancel.gcode").read_text(), LAYERS))
    pf = index_file(src)
    assert EXCLUDE in {re.sub(r"[^A-Za-z0-9_]+", "_", str(o)).strip("_").lower() for o in pf.objects}, list(pf.objects)
    # whole-layer ironing: the filament each pass moves is then known from the file alone
    # sim_latency: each capture takes 0.4 s of wall-clock time (as a real camera does), so the hold of
    # layer 2 outlasts the status polls that wait for it (Klippy answers them on its 0.25 s tick)
    opts = {"camera": "sim", "sim_preset": "poor", "sim_seed": 5, "threshold": 1, "correction": "whole",
            "sim_latency": 0.4}
    # the file calls print_start / print_end (its printer's own macros): home, and nothing
    extra = ("[clp_hold]\nwatchdog_timeout: 30\n[exclude_object]\n[gcode_arcs]\nresolution: 0.5\n"
             "[gcode_macro PRINT_START]\ngcode:\n  G28\n[gcode_macro PRINT_END]\ngcode:\n  M400\n")
    with Stack(tmp_path, clp_options=opts, extra_printer_cfg=extra) as st:
        st.upload(src)
        st.post("/printer/print/start", filename=src.name)
        st.wait_until(lambda: (lambda h: h["holding"] and h["layer"] == 2)(st.hold()),
                      timeout=60, every=0.02, what="the hold of layer 2")
        st.gcode(f"EXCLUDE_OBJECT NAME={EXCLUDE}")
        assert st.wait_print_state("complete", timeout=150) == "complete"
        st.wait_until(lambda: (st.get("/server/clp/status")["print"] or {}).get("active") is False, timeout=30,
                      what="the report")
        assert EXCLUDE.upper() in st.query("exclude_object")["exclude_object"]["excluded_objects"]
        status = st.get("/server/clp/status")
        assert status["print"]["preflight"]["ok"], status["print"]["preflight"]
        rep = st.get("/server/clp/report")["report"]
        # what Klipper's extruder did during each hold (the controller's blocks: ironing)
        extruded = {int(n): e for n, e in st.hold()["extruded"]}
    layers = {l["index"]: l for l in rep["layers"]}
    assert sorted(layers) == list(range(1, LAYERS + 1))

    def on_excluded(layer: int, x: float, y: float, margin: float = 0.3) -> bool:
        x0, y0, x1, y1 = _bbox(pf, layer, EXCLUDE)
        return x0 - margin <= x <= x1 + margin and y0 - margin <= y <= y1 + margin

    before = [d for n in (1,) for i in layers[n]["inspections"] for d in i["defects"] if on_excluded(n, d["x_mm"], d["y_mm"])]
    assert before, "the seed puts defects on the object before it is excluded (else this test proves nothing)"
    for n in range(3, LAYERS + 1):
        assert layers[n]["judged"], layers[n]
        on = [d for i in layers[n]["inspections"] for d in i["defects"] if on_excluded(n, d["x_mm"], d["y_mm"])]
        assert not on, f"layer {n}: defects counted on the excluded object: {on}"
    # No ironing over the excluded object: during each later hold Klipper's extruder moved
    # exactly what the passes extrude with the object left out (the blocks go through the
    # extra, not the console, so the filament is the Klipper-side evidence), and that is
    # clearly less than with it. Layer 2 was held when EXCLUDE_OBJECT came: it waited for
    # the hold, so layer 2 was still ironed whole.
    def ironed(n: int, excluded=()) -> float:
        return iron_pass(pf, n, flow=0.2, speed=0.6, excluded=excluded).extrusion_mm

    def close(a: float, b: float) -> bool:
        return abs(a - b) <= 0.01 * max(a, b) + 1e-3

    if layers[2]["corrected"]:
        assert close(extruded[2], layers[2]["passes"] * ironed(2)), (extruded[2], ironed(2))
    later = [n for n in range(3, LAYERS + 1) if layers[n]["corrected"]]
    assert later, "the seed corrects a layer after the exclusion (else this test proves nothing)"
    for n in range(3, LAYERS + 1):
        left_out, whole = ironed(n, [EXCLUDE]), ironed(n)
        assert left_out < whole - 0.05, f"layer {n}: the excluded object has nothing to iron on it"
        want = layers[n]["passes"] * left_out
        assert close(extruded[n], want), \
            f"layer {n}: Klipper extruded {extruded[n]} mm in the hold, the passes without {EXCLUDE} give {want}"
