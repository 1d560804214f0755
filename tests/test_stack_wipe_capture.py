"""Capture where the wipe starts, on the real stack (real Klippy + Moonraker + the component).

With the head camera's calibration in `[clp_klipper] calibration`, prepare-on-upload
places the wipe so each layer's capture pose is where its WIPE_Z stroke starts
(`START=`). The controller captures there; the [clp_hold] extra, released with `stay`,
leaves the head over the wipe's start instead of going back over the layer end, and the
file's WIPE_Z goes on from there. `camera: sim` is the only stand-in (no camera here): the
calibration written is the simulator's own camera for this file.
"""
from __future__ import annotations

import pytest

from stack import Stack, first_layers

pytestmark = pytest.mark.stack

LAYERS = 4


def test_capture_at_the_wipe_start_and_stay(tmp_path, bundled_bellow):
    from clp_klipper.gcode.index import index_file
    from clp_klipper.hosts.sim import sim_camera_model

    src = first_layers(bundled_bellow(0.3), tmp_path / "bellow_wipecap.gcode", LAYERS)
    cal = tmp_path / "clp_camera.yaml"
    sim_camera_model(index_file(str(src))).save(cal)
    opts = {"camera": "sim", "sim_preset": "good", "sim_seed": 1, "calibration": str(cal)}
    with Stack(tmp_path, clp_options=opts) as st:
        st.upload(src)
        text = (st.data / "gcodes" / src.name).read_text()
        assert "; clp wipe: wipe at the capture pose" in text, [l for l in text.splitlines() if "clp wipe" in l]
        assert sum(1 for l in text.splitlines() if l.startswith("WIPE_Z ") and " START=" in l) == LAYERS
        st.post("/printer/print/start", filename=src.name)
        assert st.wait_print_state("complete", timeout=180) == "complete"
        hold = st.hold()
        assert hold["watchdog"] == 0 and hold["held"] == LAYERS
        st.wait_until(lambda: (st.get("/server/clp/status")["print"] or {}).get("active") is False, timeout=60,
                      what="the report to be written")
        layers = st.get("/server/clp/report")["report"]["layers"]
        at_wipe = [l["index"] for l in layers if l.get("at_wipe")]
        assert at_wipe, "no layer was captured at the wipe's start"
        # every layer captured over the wipe's start stayed there (no way back over the part) ...
        assert hold["stayed"] == len(at_wipe), (hold, at_wipe)
        # ... and its WIPE_Z still ran, from there
        assert st.macro_vars("_CLP_STATE")["wipes"] == LAYERS
        assert all(l["judged"] for l in layers)
