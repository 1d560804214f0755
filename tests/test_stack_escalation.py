"""Escalation `pause` on the real stack: a layer whose defects remain after the
last ironing pass is handed to the user's own PAUSE (their parking runs, on
purpose), and nothing resumes it by itself — not the component, not the
watchdog, even after the watchdog's time. The user's RESUME goes on. The user's
macros are the real Mainsail client.cfg.
`camera: sim` is the one stand-in (no camera here)."""
from __future__ import annotations

import time

import pytest

from stack import Stack, first_layers

pytestmark = pytest.mark.stack

LAYERS = 6
WATCHDOG = 5


def test_escalation_pause_is_handed_to_the_user(tmp_path, bundled_bellow):
    src = first_layers(bundled_bellow(0.3), tmp_path / "bellow_esc.gcode", LAYERS)
    opts = {"camera": "sim", "sim_preset": "poor", "sim_seed": 3, "escalation": "pause", "max_passes": 1}
    with Stack(tmp_path, clp_options=opts, extra_printer_cfg=f"[clp_hold]\nwatchdog_timeout: {WATCHDOG}\n") as st:
        st.upload(src)
        user0 = st.user_runs()
        st.post("/printer/print/start", filename=src.name)
        handed = 0
        while True:
            # a clp hold is never a pause: `paused` here is only ever the hand-over
            state = st.wait_print_state("paused", "complete", timeout=120)
            if state == "complete":
                break
            h = st.hold()
            assert h["handed"] == handed + 1 and not h["holding"], h
            handed = h["handed"]
            st.wait_until(lambda: (st.get("/server/clp/status")["last_layer"] or {}).get("outcome") == "handed to the user",
                          timeout=10, what="the layer's record")
            last = st.get("/server/clp/status")["last_layer"]
            assert last["escalated"]
            if handed == 1:                     # once is enough to show nothing resumes it
                time.sleep(WATCHDOG + 1.5)
            assert st.query("print_stats")["print_stats"]["state"] == "paused"
            assert st.hold()["watchdog"] == 0
            st.post("/printer/print/resume")
            st.wait_until(lambda: st.query("print_stats")["print_stats"]["state"] != "paused", timeout=30,
                          what="the print to go on")
        assert handed >= 1, "this seed leaves defects after one pass on some layer"
        runs = st.user_runs()
        assert runs["pause"] - user0["pause"] == handed and runs["resume"] - user0["resume"] == handed
        assert st.hold()["held"] == LAYERS and st.macro_vars("_CLP_STATE")["wipes"] == LAYERS
        said = [m["message"] for m in st.gcode_store() if m["type"] == "response"]
        assert sum("the print is paused, RESUME when ready" in m for m in said) == handed
