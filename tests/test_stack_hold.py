"""Who owns the toolhead during a layer hold, on the real stack: real Klippy with the
[clp_hold] extra linked into its extras, real Moonraker with the component, the real
Mainsail client.cfg as the user's macros. `camera: sim` is the only stand-in (no camera
here); `sim_latency` makes each capture take 1.5 s of wall-clock time, as a real camera
takes its time, so a test can act during a hold.

Each case: a user (UI button, console line, emergency stop) or another party acts while
a layer is held; the hold ends, their command runs next, and nothing of ours moves after.
"""
from __future__ import annotations

import threading
import time
import urllib.error

import pytest

from stack import Stack, first_layers

pytestmark = pytest.mark.stack

LAYERS = 4
LATENCY = 1.5
OPTIONS = {"camera": "sim", "sim_preset": "good", "sim_seed": 1, "sim_latency": LATENCY}


@pytest.fixture(scope="module")
def stack(tmp_path_factory, bundled_bellow):
    tmp = tmp_path_factory.mktemp("stack-hold")
    src = first_layers(bundled_bellow(0.3), tmp / "bellow_hold.gcode", LAYERS)
    with Stack(tmp, clp_options=OPTIONS) as st:
        st.upload(src)
        st.src = src
        yield st


def _start(st: Stack) -> dict:
    if st.query("print_stats")["print_stats"]["state"] in ("printing", "paused"):
        st.post("/printer/print/cancel")
        st.wait_print_state("cancelled", "standby", "complete", timeout=60)
    before = st.hold()
    st.post("/printer/print/start", filename=st.src.name)
    return before


def _at_hold(st: Stack, layer: int) -> dict:
    return st.wait_until(lambda: (lambda h: h if h["holding"] and h["layer"] == layer else None)(st.hold()),
                         timeout=60, every=0.02, what=f"the hold of layer {layer}")


def _timed(fn) -> tuple[float, object]:
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def test_print_stays_printing_and_idle_timeout_printing(stack):
    st = stack
    _start(st)
    _at_hold(st, 2)
    q = st.query("print_stats", "idle_timeout", "pause_resume")
    assert q["print_stats"]["state"] == "printing"
    assert q["idle_timeout"]["state"] == "Printing"
    assert q["pause_resume"]["is_paused"] is False
    assert st.wait_print_state("complete", timeout=120) == "complete"


def test_ui_pause_ends_the_hold_and_is_the_users(stack):
    """Mainsail's Pause button (printer.print.pause) during a hold: the hold ends at once, the
    user's real PAUSE macro runs next and parks; nothing of ours moves after; RESUME goes on."""
    st = stack
    user0 = st.user_runs()
    before = _start(st)
    _at_hold(st, 2)
    dt, _ = _timed(lambda: st.post("/printer/print/pause"))
    assert dt < LATENCY, f"the pause waited {dt:.2f} s for the inspection"
    assert st.wait_print_state("paused", timeout=30) == "paused"
    h = st.hold()
    assert h["holding"] is False and h["last_outcome"] == "ended" and h["ended_early"] == before["ended_early"] + 1
    assert st.user_runs()["pause"] == user0["pause"] + 1
    parked = st.query("toolhead")["toolhead"]["position"]
    time.sleep(LATENCY + 1.0)        # the controller's capture finishes meanwhile: it must not move
    assert st.query("toolhead")["toolhead"]["position"] == parked
    layer2 = [e for e in st.get("/server/clp/report")["report"]["layers"] if e["index"] == 2]
    assert layer2 and not layer2[0].get("corrected")
    st.post("/printer/print/resume")
    assert st.wait_print_state("complete", timeout=120) == "complete"
    after = st.hold()
    assert after["held"] - before["held"] == LAYERS and after["watchdog"] == before["watchdog"]
    assert st.user_runs()["resume"] == user0["resume"] + 1


def test_foreign_resume_during_a_hold_moves_nothing(stack):
    """A RESUME nobody of ours sent (the UI's button, a console line, a timelapse macro)
    during a hold: it waits for the hold, then Klipper says the print is not paused; the
    controller never drives a running print, every layer is inspected."""
    st = stack
    before = _start(st)
    _at_hold(st, 2)
    out: dict = {}
    th = threading.Thread(target=lambda: out.setdefault("r", _timed(lambda: st.gcode("RESUME"))), daemon=True)
    th.start()
    th.join(30)
    assert st.wait_print_state("complete", timeout=120) == "complete"
    after = st.hold()
    assert after["held"] - before["held"] == LAYERS
    assert after["watchdog"] == before["watchdog"] and after["ended_early"] == before["ended_early"]
    said = [m["message"] for m in st.gcode_store(200) if m["type"] == "response"]
    assert any("not paused" in m for m in said)
    rep = st.get("/server/clp/report")["report"]
    assert [l["index"] for l in rep["layers"]] == list(range(1, LAYERS + 1))
    assert all(l["judged"] for l in rep["layers"])


def test_ui_cancel_ends_the_hold_nothing_moves_after(stack):
    st = stack
    _start(st)
    _at_hold(st, 2)
    dt, _ = _timed(lambda: st.post("/printer/print/cancel"))
    assert dt < LATENCY, f"the cancel waited {dt:.2f} s for the inspection"
    assert st.wait_print_state("cancelled", "standby", timeout=30) in ("cancelled", "standby")
    p1 = st.query("toolhead")["toolhead"]["position"]
    time.sleep(LATENCY + 1.0)
    assert st.query("toolhead")["toolhead"]["position"] == p1
    assert st.hold()["holding"] is False
    # the component recorded the layer (ended early), and the report was written
    st.wait_until(lambda: not st.get("/server/clp/status")["print"]["active"], timeout=30, what="report written")


def test_console_m112_ends_the_hold_at_once(stack):
    """M112 typed on the console is a G-code script: it waits for the G-code queue the hold
    keeps, so the component ends the hold as soon as Moonraker announces the script."""
    st = stack
    _start(st)
    _at_hold(st, 2)
    try:
        dt, _ = _timed(lambda: st.gcode("M112", timeout=30))
    except urllib.error.HTTPError:
        dt = None
    st.wait_until(lambda: st.get("/printer/info")["state"] == "shutdown", timeout=10, what="shutdown")
    assert dt is None or dt < LATENCY
    st.post("/printer/firmware_restart")
    st.wait_ready()


def test_emergency_stop_endpoint_acts_at_once(stack):
    st = stack
    _start(st)
    _at_hold(st, 2)
    dt, _ = _timed(lambda: st.post("/printer/emergency_stop"))
    assert dt < LATENCY
    st.wait_until(lambda: st.get("/printer/info")["state"] == "shutdown", timeout=10, what="shutdown")
    st.post("/printer/firmware_restart")
    st.wait_ready()


def test_blocks_need_the_hold_and_its_token(stack):
    """Moonraker passes Klipper's endpoints on to every client: a block without the active
    hold's id and token is refused, and nothing moves."""
    st = stack
    _start(st)
    h = _at_hold(st, 2)
    p0 = st.query("toolhead")["toolhead"]["position"]
    code, body = st.http_error("POST", "/printer/clp_hold/run",
                               body={"hold": h["hold"], "token": "0" * 32, "script": "G91\nG1 Z50\nG90"})
    assert code >= 400 and "wrong token" in body
    code, body = st.http_error("POST", "/printer/clp_hold/run", body={"hold": h["hold"] + 7, "token": "x", "script": "G1 X0"})
    assert code >= 400 and "not active" in body
    code, body = st.http_error("POST", "/printer/clp_hold/release", body={"hold": h["hold"], "token": "bad"})
    assert code >= 400
    code, body = st.http_error("POST", "/printer/clp_hold/state", body={"hold": h["hold"], "token": "bad"})
    assert code >= 400 and "wrong token" in body
    assert st.query("toolhead")["toolhead"]["position"][2] < p0[2] + 5
    assert st.wait_print_state("complete", timeout=120) == "complete"


def test_hooks_pressed_by_hand_say_what_they_are(stack):
    st = stack
    if st.query("print_stats")["print_stats"]["state"] in ("printing", "paused"):
        st.post("/printer/print/cancel")
    st.gcode("G28")
    p0 = st.query("toolhead")["toolhead"]["position"]
    st.gcode("CAPTURE_LAYER")
    st.gcode("WIPE_Z")
    said = [m["message"] for m in st.gcode_store(20) if m["type"] == "response"]
    assert any("CAPTURE_LAYER is the layer hook that clp prepare" in m for m in said)
    assert any("WIPE_Z is the wipe stroke that clp prepare" in m for m in said)
    assert st.query("toolhead")["toolhead"]["position"] == p0
    # typed with parameters outside a print: no hold, no move, a clear line
    st.gcode("CAPTURE_LAYER LAYER=3 Z=0.9")
    assert st.query("toolhead")["toolhead"]["position"] == p0
    said = [m["message"] for m in st.gcode_store(20) if m["type"] == "response"]
    assert any("holds only a print from the virtual SD card" in m for m in said)
