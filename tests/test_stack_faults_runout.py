"""A filament runout while a layer is held, on real Klippy + real Moonraker with the
[clp_hold] extra, the real Mainsail client.cfg and a real [filament_switch_sensor]
(pause_on_runout). No [clp_klipper] component: the test plays the controller.

Klipper's runout helper pauses "from an event": it calls pause_resume's
send_pause_command at once (the virtual SD card stops after the line that runs), and
queues `PAUSE` + runout_gcode behind the G-code queue the hold keeps. The hold sees
the pause pending, ends (queued blocks dropped, no more accepted), puts the head back
over the layer end, and the runout's PAUSE follows. In file-output mode the sensor's
pin is never read, so no runout event can come from it here: the test sends the base
PAUSE (PAUSE_BASE, which starts with the same send_pause_command) inside the hold, the
state a runout event leaves. Whatever paused, nothing of ours runs after it, and the
user's RESUME finishes the print with every later layer inspected.
"""
from __future__ import annotations

import pytest

from stack import Stack, first_layers
from test_stack_macros import FakeController

pytestmark = pytest.mark.stack

LAYERS = 3
SENSOR = "[filament_switch_sensor runout]\nswitch_pin: ^PK0\npause_on_runout: True\n"


def test_a_pause_from_an_event_ends_the_hold(tmp_path, bundled_bellow):
    from clp_klipper.gcode.prepare import prepare_file

    with Stack(tmp_path, with_component=False, extra_printer_cfg=SENSOR) as st:
        src = first_layers(bundled_bellow(0.3), st.data / "gcodes" / "bellow_runout.gcode", LAYERS)
        prepare_file(src, keep_original=False)
        ctl = FakeController(st)
        try:
            st.post("/printer/print/start", filename=src.name)
            b = ctl.next_begin()
            ctl.hold("accept", b, inspect=True)
            out = ctl.hold("run", b, script="PAUSE_BASE")        # pause_resume.send_pause_command, as a runout does
            assert "result" in out
            st.wait_until(lambda: not st.hold()["holding"], timeout=10, what="the hold to end")
            h = st.hold()
            assert h["last_outcome"] == "paused" and h["ended_early"] == 1
            late = ctl.hold("run", b, script="G91\nG1 Z5\nG90")
            assert "error" in late and "not active" in late["error"]["message"]
            assert st.wait_print_state("paused", timeout=10) == "paused"
            msgs = [m["message"] for m in st.gcode_store()]
            assert any("a pause was requested during the inspection" in m for m in msgs), msgs[-10:]
            st.gcode("SET_FILAMENT_SENSOR SENSOR=runout ENABLE=0")
            st.post("/printer/print/resume")
            for _ in range(LAYERS - 1):
                b = ctl.next_begin()
                ctl.hold("accept", b, inspect=True)
                ctl.hold("release", b, outcome="released", message=f"layer {b['layer']}: test, clean")
            assert st.wait_print_state("complete", timeout=60) == "complete"
            assert st.hold()["held"] == LAYERS
        finally:
            ctl.close()
