"""A filament runout while a layer is held and nobody answers it (Moonraker or the
agent away), on real Klippy + real Moonraker with macros/clp.cfg and a real
[filament_switch_sensor] (pause_on_runout). No [clp_klipper] component: the test
connects the macros itself and then answers nothing, so Klipper's watchdog decides.

In file-output mode the sensor's pin is never read, so it reports "no filament"
from the start: exactly what it reports after a runout. The watchdog then does not
resume the print: it hands it to the user's PAUSE and says why. With the sensor
disabled (SET_FILAMENT_SENSOR ENABLE=0) the watchdog releases holds as usual and
the print completes.
"""
from __future__ import annotations

import time

import pytest

from stack import Stack, first_layers

pytestmark = pytest.mark.stack

LAYERS = 3
SENSOR = "[filament_switch_sensor runout]\nswitch_pin: ^PK0\npause_on_runout: True\n"


def test_watchdog_never_resumes_into_a_runout(tmp_path, bundled_bellow):
    from clp_klipper.gcode.prepare import prepare_file

    with Stack(tmp_path, with_component=False, extra_printer_cfg=SENSOR) as st:
        src = first_layers(bundled_bellow(0.3), st.data / "gcodes" / "bellow_runout.gcode", LAYERS)
        prepare_file(src, keep_original=False)
        assert st.query("filament_switch_sensor runout")["filament_switch_sensor runout"]["filament_detected"] is False
        st.gcode("_CLP_CONNECT CONNECTED=1 TIMEOUT=1.5")        # a controller that will not answer
        st.post("/printer/print/start", filename=src.name)
        st.wait_until(lambda: st.macro_vars("_CLP_STATE")["held"], timeout=30, every=0.05, what="the first hold")
        st.wait_until(lambda: st.macro_vars("_CLP_STATE")["handed"] == 1, timeout=15, what="the watchdog to hand over")
        time.sleep(1.0)
        v = st.macro_vars("_CLP_STATE")
        assert st.query("print_stats")["print_stats"]["state"] == "paused"
        assert v["held"] is False and v["watchdog_releases"] == 0 and v["retracted"] == 0.0
        assert st.macro_vars("PAUSE")["ran"] == 1                # the user's PAUSE (parks)
        msgs = [m["message"] for m in st.gcode_store()]
        assert any("filament sensor runout reports no filament" in m for m in msgs), msgs[-10:]
        # filament "loaded" (the sensor off here), the user resumes: the rest prints, holds released by the watchdog
        st.gcode("SET_FILAMENT_SENSOR SENSOR=runout ENABLE=0")
        st.gcode("RESUME")
        assert st.wait_print_state("complete", timeout=60) == "complete"
        v = st.macro_vars("_CLP_STATE")
        assert v["captures"] == LAYERS and v["watchdog_releases"] == LAYERS - 1 and v["handed"] == 1
