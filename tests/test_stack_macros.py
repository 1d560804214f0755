"""macros/clp.cfg on real Klippy (file-output mode) through real Moonraker, with
no [clp_klipper] component: the test itself plays the controller (or its
absence), so the macros' own guarantees are checked alone:

* no component connected -> CAPTURE_LAYER never holds (the print just runs);
* a hold nobody answers is released by the watchdog; a stale watchdog never
  resumes a print the user paused, nor a later hold;
* the base PAUSE/RESUME are found under a Fluidd-style rename (BASE_PAUSE)
  and the user's macros never run for a hold;
* WIPE_Z moves exactly like clp_klipper.gcode.wipe.wipe_stroke_from_params;
* bad parameters are rejected with a clear error.
"""
from __future__ import annotations

import re
import time
import urllib.error

import pytest

from stack import USER_MACROS, Stack, first_layers

pytestmark = pytest.mark.stack

FLUIDD_MACROS = USER_MACROS.replace("PAUSE_BASE", "BASE_PAUSE").replace("RESUME_BASE", "BASE_RESUME")
LAYERS = 4


@pytest.fixture(scope="module")
def stack(tmp_path_factory, bundled_bellow):
    from clp_klipper.gcode.prepare import prepare_file

    tmp = tmp_path_factory.mktemp("stack-macros")
    with Stack(tmp, with_component=False, user_macros=FLUIDD_MACROS) as st:
        src = first_layers(bundled_bellow(0.3), st.data / "gcodes" / "bellow_macros.gcode", LAYERS)
        prepare_file(src, keep_original=False)
        st.src = src
        yield st


def _vars(st):
    return st.macro_vars("_CLP_STATE")


def _wait_hold(st, layer, timeout=30):
    return st.wait_until(lambda: (lambda v: v if v["held"] and v["pending"] == layer else None)(_vars(st)),
                         timeout=timeout, every=0.02, what=f"hold of layer {layer}")


def test_without_component_no_hold(stack):
    st = stack
    assert _vars(st)["controller"] is False
    st.post("/printer/print/start", filename=st.src.name)
    assert st.wait_print_state("complete", timeout=60) == "complete"
    v = _vars(st)
    assert v["captures"] == 0 and v["skipped"] == LAYERS and v["wipes"] == LAYERS
    msgs = [m["message"] for m in st.gcode_store()]
    assert sum("Moonraker component is not connected" in m for m in msgs) == 1   # said once, not per layer


def test_watchdog_and_stale_watchdog_guards(stack):
    st = stack
    st.gcode("_CLP_CONNECT CONNECTED=1 TIMEOUT=60")   # a controller that will not answer
    base = _vars(st)
    st.post("/printer/print/start", filename=st.src.name)

    # hold 1: the user pauses during it (what the component does on /printer/print/pause), then a stale timer fires
    _wait_hold(st, 1)
    st.gcode(f"_CLP_HAND_OVER HOLD={_vars(st)['hold']} USER=1")
    st.post("/printer/print/pause")                    # the user's PAUSE macro (parks)
    st.gcode("UPDATE_DELAYED_GCODE ID=_CLP_WATCHDOG DURATION=0.5")
    time.sleep(1.2)
    assert st.query("print_stats")["print_stats"]["state"] == "paused"
    assert _vars(st)["watchdog_releases"] == base["watchdog_releases"]
    assert st.macro_vars("PAUSE")["ran"] == 1

    # hold 2: a timer armed for an older hold id must not release it
    st.gcode("_CLP_CONNECT CONNECTED=1 TIMEOUT=2")
    st.post("/printer/print/resume")                   # the user's RESUME
    v = _wait_hold(st, 2)
    st.gcode(f"SET_GCODE_VARIABLE MACRO=_CLP_STATE VARIABLE=watch VALUE={v['hold'] - 1}")
    time.sleep(2.6)
    v2 = _vars(st)
    assert v2["held"] and v2["pending"] == 2 and v2["watchdog_releases"] == base["watchdog_releases"]
    # ... and re-armed for the right id, it releases
    st.gcode(f"SET_GCODE_VARIABLE MACRO=_CLP_STATE VARIABLE=watch VALUE={v['hold']}")
    st.gcode("UPDATE_DELAYED_GCODE ID=_CLP_WATCHDOG DURATION=0.5")

    # holds 3 and 4: nobody answers, the watchdog (2 s) releases them
    assert st.wait_print_state("complete", timeout=60) == "complete"
    v3 = _vars(st)
    assert v3["watchdog_releases"] - base["watchdog_releases"] == 3
    assert v3["captures"] - base["captures"] == LAYERS and v3["wipes"] - base["wipes"] == LAYERS
    assert v3["held"] is False and v3["stuck"] == 0
    assert st.macro_vars("PAUSE")["ran"] == 1 and st.macro_vars("RESUME")["ran"] == 1   # only the user's own
    msgs = [m["message"] for m in st.gcode_store()]
    assert sum("no answer from the controller" in m for m in msgs) == 3


def test_keepalive_and_release_refuse_a_stale_hold(stack):
    st = stack
    for cmd in ("_CLP_KEEPALIVE HOLD=999", "_CLP_RELEASE HOLD=999", "_CLP_HAND_OVER HOLD=999"):
        code, body = st.http_error("POST", "/printer/gcode/script", body={"script": cmd})
        assert code == 400 and "is not active" in body


@pytest.mark.parametrize("layer", [3, 4])
def test_wipe_z_moves_like_the_pure_stroke(stack, layer):
    from clp_klipper.gcode.wipe import wipe_stroke_from_params

    st = stack
    st.gcode("G28\nG90\nM83\nG1 Z5 F600\nG1 X100 Y100 F6000")
    params = {"LAYER": layer, "Z": 0.9, "HEIGHT": 0.3, "X": 150.761, "Y": 98.111, "SIZE": 20, "WIDTH": 0.45,
              "E_PER_MM": 0.056126, "F": 900, "TRAVEL_F": 9000, "RETRACT": 0.8, "RETRACT_F": 2100, "LIFT": 0.6}
    e0 = st.query("toolhead")["toolhead"]["position"][3]
    st.gcode("WIPE_Z " + " ".join(f"{k}={v}" for k, v in params.items()))
    th = st.query("toolhead", "gcode_move")
    pos = th["toolhead"]["position"]
    ref = wipe_stroke_from_params(params)
    moves = [l for l in ref.splitlines() if l.startswith("G1 X")]
    x, y = (float(re.search(r"X(-?[\d.]+)", moves[-1]).group(1)), float(re.search(r"Y(-?[\d.]+)", moves[-1]).group(1)))
    e_total = sum(float(m) for m in re.findall(r"\bE(-?[\d.]+)", ref))
    assert pos[0] == pytest.approx(x, abs=1e-3) and pos[1] == pytest.approx(y, abs=1e-3)
    assert pos[2] == pytest.approx(0.9, abs=1e-4)
    assert pos[3] - e0 == pytest.approx(e_total, abs=1e-4)
    assert th["gcode_move"]["absolute_extrude"] is False   # M83 restored (it was M83 before)


@pytest.mark.parametrize("cmd, words", [
    ("CAPTURE_LAYER Z=1", "LAYER must be a layer number"),
    ("CAPTURE_LAYER LAYER=2 Z=abc", "Z must be the layer height"),
    ("CAPTURE_LAYER LAYER=2 Z=1 XMIN=1 YMIN=1", "all of XMIN YMIN XMAX YMAX"),
    ("CAPTURE_LAYER LAYER=2 Z=1 XMIN=9 YMIN=1 XMAX=2 YMAX=5", "bad bounding box"),
    ("WIPE_Z LAYER=1 Z=0.3 X=240 Y=10 SIZE=20 E_PER_MM=0.05 F=900", "must lie on the bed"),
    ("WIPE_Z LAYER=1 Z=0.3 X=10 Y=10 SIZE=20 E_PER_MM=5 F=900", "E_PER_MM"),
    ("WIPE_Z LAYER=1 Z=0.3 X=10 Y=10 SIZE=20 E_PER_MM=0.05 F=0", "F, TRAVEL_F and RETRACT_F"),
    ("_CLP_CONNECT TIMEOUT=0", "TIMEOUT must be"),
])
def test_bad_parameters_rejected(stack, cmd, words):
    code, body = stack.http_error("POST", "/printer/gcode/script", body={"script": cmd})
    assert code == 400 and words in body, body


def test_public_macros_have_descriptions(stack):
    cfg = stack.query("configfile")["configfile"]["settings"]
    for name in ("capture_layer", "wipe_z", "clp_enable", "clp_disable", "clp_status"):
        assert cfg[f"gcode_macro {name}"]["description"].startswith("clp:")


def test_bad_setting_skips_inspection_without_ending_the_print(stack):
    st = stack
    st.gcode("_CLP_CONNECT CONNECTED=1 TIMEOUT=60\nSET_GCODE_VARIABLE MACRO=_CLP_SETTINGS VARIABLE=lift VALUE=-3")
    try:
        base = _vars(st)
        st.post("/printer/print/start", filename=st.src.name)
        assert st.wait_print_state("complete", timeout=60) == "complete"
        v = _vars(st)
        assert v["captures"] == base["captures"] and v["skipped"] - base["skipped"] == LAYERS
        assert any("check [gcode_macro _CLP_SETTINGS]" in m["message"] for m in st.gcode_store(200))
    finally:
        st.gcode("SET_GCODE_VARIABLE MACRO=_CLP_SETTINGS VARIABLE=lift VALUE=1.0\n_CLP_CONNECT CONNECTED=0")


def test_wipe_z_in_an_absolute_e_file_restores_the_e_coordinate(stack):
    """A file in M82 (absolute E): the stroke runs in M83, then the file's E coordinate
    and mode come back, so its next G1 E... extrudes what the slicer meant."""
    from clp_klipper.gcode.wipe import wipe_stroke_from_params

    st = stack
    st.gcode("G28\nG90\nM82\nG1 Z5 F600\nG1 X100 Y100 F6000\nG92 E123.4\nG1 F1800")
    params = {"LAYER": 2, "Z": 0.6, "HEIGHT": 0.3, "X": 150.761, "Y": 98.111, "SIZE": 20, "WIDTH": 0.45,
              "E_PER_MM": 0.056126, "F": 900, "TRAVEL_F": 9000, "RETRACT": 0.8, "RETRACT_F": 2100, "LIFT": 0.6,
              "ABS_E": 1, "E": 123.4, "RESTORE_F": 1800}
    e0 = st.query("toolhead")["toolhead"]["position"][3]
    st.gcode("WIPE_Z " + " ".join(f"{k}={v}" for k, v in params.items()))
    q = st.query("toolhead", "gcode_move")
    ref = wipe_stroke_from_params(params)
    e_total = sum(float(m) for m in re.findall(r"^G1 [^\n]*\bE(-?[\d.]+)", ref, re.M))
    assert q["toolhead"]["position"][3] - e0 == pytest.approx(e_total, abs=1e-4)
    assert q["gcode_move"]["absolute_extrude"] is True
    assert q["gcode_move"]["gcode_position"][3] == pytest.approx(123.4, abs=1e-4)
    assert q["gcode_move"]["speed"] == pytest.approx(1800, abs=1e-3)   # mm/min, the file's feedrate
    st.gcode("M83")
