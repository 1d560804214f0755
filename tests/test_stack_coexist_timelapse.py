"""clp-klipper beside moonraker-timelapse on the real stack (real Klippy + real
Moonraker + the [clp_klipper] component; `camera: sim` for clp).

Stand-in: moonraker-timelapse itself is not installed here. Its macro pair is
replaced by one of the same shape (TIMELAPSE_TAKE_FRAME saves the gcode state,
retracts, calls the *renamed base* PAUSE looked up in configfile settings, parks,
sets `takingframe`, and polls it from a [delayed_gcode] every 0.5 s, then base
RESUME, unretract, restore), and its Moonraker side (which takes the picture and
clears `takingframe`) by a thread of this test that does the same through
Moonraker's G-code API. The file carries TIMELAPSE_TAKE_FRAME where the slicer's
"before layer change" G-code puts it (after ;LAYER_CHANGE ;Z ;HEIGHT).

The order at each layer boundary: CAPTURE_LAYER n (clp's hold: inspect, maybe
iron layer n), WIPE_Z n, then ;LAYER_CHANGE and TIMELAPSE_TAKE_FRAME (the frame
shows layer n as clp left it), then layer n+1. Both use Klipper's base
PAUSE/RESUME and never run the user's PAUSE/RESUME macros.
"""
from __future__ import annotations

import threading
import time

import pytest

from stack import USER_MACROS, Stack, first_layers

pytestmark = pytest.mark.stack

LAYERS = 4

TIMELAPSE_STANDIN = """
[gcode_macro TIMELAPSE_TAKE_FRAME]
description: stand-in of moonraker-timelapse's macro (same shape: base PAUSE, park, poll a variable)
variable_takingframe: False
variable_frames: 0
variable_order: []
variable_park_x: 240.0
variable_park_y: 200.0
variable_retract: 1.0
gcode:
  {% set tl = printer["gcode_macro TIMELAPSE_TAKE_FRAME"] %}
  {% set pause_base = printer.configfile.settings.get("gcode_macro pause", {}).get("rename_existing") or "PAUSE" %}
  {% if not tl.takingframe and not printer.pause_resume.is_paused %}
    SET_GCODE_VARIABLE MACRO=TIMELAPSE_TAKE_FRAME VARIABLE=order VALUE="{(tl.order + [['frame', printer['gcode_macro _CLP_STATE'].layer, printer['gcode_macro _CLP_STATE'].held]])}"
    SAVE_GCODE_STATE NAME=TIMELAPSE_TAKE_FRAME
    M83
    G1 E-{tl.retract} F2100
    {pause_base}
    G90
    G1 X{tl.park_x} Y{tl.park_y} F9000
    M400
    SET_GCODE_VARIABLE MACRO=TIMELAPSE_TAKE_FRAME VARIABLE=takingframe VALUE=True
    UPDATE_DELAYED_GCODE ID=_WAIT_TIMELAPSE_TAKE_FRAME DURATION=0.5
  {% endif %}

[delayed_gcode _WAIT_TIMELAPSE_TAKE_FRAME]
gcode:
  {% set tl = printer["gcode_macro TIMELAPSE_TAKE_FRAME"] %}
  {% set resume_base = printer.configfile.settings.get("gcode_macro resume", {}).get("rename_existing") or "RESUME" %}
  {% if tl.takingframe %}
    UPDATE_DELAYED_GCODE ID=_WAIT_TIMELAPSE_TAKE_FRAME DURATION=0.5
  {% else %}
    SET_GCODE_VARIABLE MACRO=TIMELAPSE_TAKE_FRAME VARIABLE=frames VALUE={tl.frames + 1}
    {resume_base} VELOCITY=150
    M83
    G1 E{tl.retract} F2100
    RESTORE_GCODE_STATE NAME=TIMELAPSE_TAKE_FRAME
  {% endif %}
"""


def with_timelapse(path):
    """Insert TIMELAPSE_TAKE_FRAME after each ;LAYER_CHANGE ;Z ;HEIGHT block (PrusaSlicer's
    before-layer-change G-code position), as a user of moonraker-timelapse has it."""
    out, pending = [], False
    for line in path.read_text().splitlines(keepends=True):
        out.append(line)
        if line.startswith(";LAYER_CHANGE"):
            pending = True
        elif pending and line.startswith(";HEIGHT"):
            out.append("TIMELAPSE_TAKE_FRAME\n")
            pending = False
    path.write_text("".join(out))
    return path


class TimelapseAnswer(threading.Thread):
    """What moonraker-timelapse's component does per frame: see `takingframe`, take the
    picture (here: wait as long as a snapshot takes), clear the variable."""

    def __init__(self, st: Stack):
        super().__init__(daemon=True)
        self.st, self.stop, self.answered, self.positions = st, threading.Event(), 0, []

    def run(self):
        while not self.stop.is_set():
            try:
                q = self.st.query("gcode_macro TIMELAPSE_TAKE_FRAME", "toolhead")
                if q["gcode_macro TIMELAPSE_TAKE_FRAME"]["takingframe"]:
                    self.positions.append(q["toolhead"]["position"][:2])
                    time.sleep(0.2)
                    self.st.gcode("SET_GCODE_VARIABLE MACRO=TIMELAPSE_TAKE_FRAME VARIABLE=takingframe VALUE=False")
                    self.answered += 1
            except Exception:  # noqa: BLE001 - keep answering
                pass
            time.sleep(0.05)


def test_clp_and_timelapse_both_work(tmp_path, bundled_bellow):
    src = with_timelapse(first_layers(bundled_bellow(0.3), tmp_path / "bellow_timelapse.gcode", LAYERS))
    opts = {"camera": "sim", "sim_preset": "poor", "sim_seed": 3, "watchdog_timeout": 30}
    with Stack(tmp_path, clp_options=opts, user_macros=USER_MACROS + TIMELAPSE_STANDIN) as st:
        st.upload(src)
        stored = (st.data / "gcodes" / src.name).read_text()
        assert stored.count("\nCAPTURE_LAYER LAYER=") == LAYERS and stored.count("\nTIMELAPSE_TAKE_FRAME\n") == LAYERS
        # in the file: clp's hold of layer n comes before the frame at the change to layer n+1
        assert stored.index("CAPTURE_LAYER LAYER=1 ") < stored.index("TIMELAPSE_TAKE_FRAME", stored.index(";Z:0.6"))
        answer = TimelapseAnswer(st)
        answer.start()
        st.post("/printer/print/start", filename=src.name)
        try:
            assert st.wait_print_state("complete", timeout=150) == "complete"
        finally:
            answer.stop.set()
            answer.join(5)
        tl = st.macro_vars("TIMELAPSE_TAKE_FRAME")
        clp = st.macro_vars("_CLP_STATE")
        assert tl["frames"] == LAYERS and answer.answered == LAYERS and tl["takingframe"] is False
        assert clp["captures"] == LAYERS and clp["released"] == LAYERS and clp["watchdog_releases"] == 0
        # the order Klipper ran them in: each frame after clp had finished the layer before it
        assert [o[1] for o in tl["order"]] == list(range(0, LAYERS)), tl["order"]
        assert not any(o[2] for o in tl["order"]), "a frame was taken while clp held the print"
        # every frame at the park position (its pause was its own, not clp's capture pose)
        assert all(abs(x - 240.0) < 0.01 and abs(y - 200.0) < 0.01 for x, y in answer.positions)
        assert st.macro_vars("PAUSE")["ran"] == 0 and st.macro_vars("RESUME")["ran"] == 0
        st.wait_until(lambda: (st.get("/server/clp/status")["print"] or {}).get("active") is False, timeout=30,
                      what="the report")
        rep = st.get("/server/clp/report")["report"]
        assert [l["index"] for l in rep["layers"]] == list(range(1, LAYERS + 1))
        assert sum(1 for l in rep["layers"] if l["judged"]) >= LAYERS - 1
