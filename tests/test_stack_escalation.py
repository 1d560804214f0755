"""Escalation `pause` on the real stack: a layer whose defects remain after the
last ironing pass is handed to the user's own PAUSE (their parking runs, on
purpose), and nothing resumes it by itself — not the component, not the
watchdog, even after the watchdog's time. The user's RESUME goes on.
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
    opts = {"camera": "sim", "sim_preset": "poor", "sim_seed": 3, "escalation": "pause", "max_passes": 1,
            "watchdog_timeout": WATCHDOG}
    with Stack(tmp_path, clp_options=opts) as st:
        st.upload(src)
        st.post("/printer/print/start", filename=src.name)
        handed = 0
        while True:
            state = st.wait_print_state("paused", "complete", timeout=120)
            if state == "complete":
                break
            v = st.macro_vars("_CLP_STATE")
            if v["handed"] == handed:          # our own hold (the component at work) or its release
                time.sleep(0.1)
                continue
            # handed over: wait past the watchdog's time, it must stay paused
            assert v["handed"] == handed + 1 and not v["held"], v
            handed = v["handed"]
            last = st.get("/server/clp/status")["last_layer"]
            assert last["outcome"] == "handed to the user" and last["escalated"]
            if handed == 1:                     # once is enough to show the watchdog leaves it alone
                time.sleep(WATCHDOG + 1.5)
            assert st.query("print_stats")["print_stats"]["state"] == "paused"
            assert st.macro_vars("_CLP_STATE")["watchdog_releases"] == 0
            st.post("/printer/print/resume")
            st.wait_until(lambda: st.query("print_stats")["print_stats"]["state"] != "paused"
                          or st.macro_vars("_CLP_STATE")["held"], timeout=30, what="the print to go on")
        assert handed >= 1, "this seed leaves defects after one pass on some layer"
        assert st.macro_vars("PAUSE")["ran"] == handed
        assert st.macro_vars("RESUME")["ran"] == handed
        v = st.macro_vars("_CLP_STATE")
        assert v["captures"] == LAYERS and v["wipes"] == LAYERS and v["retracted"] == 0.0
