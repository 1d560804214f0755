"""The toggle on the real stack: POST /server/clp/enable and CLP_DISABLE /
CLP_ENABLE on the console take effect from the next layer; Moonraker's
database is the truth and is pushed to the macros whenever Klippy becomes
ready, so the setting survives a Klippy restart (process killed, or RESTART).
`camera: sim` is the only stand-in (no camera here)."""
from __future__ import annotations

import time

import pytest

from stack import Stack, first_layers

pytestmark = pytest.mark.stack

LAYERS = 4


@pytest.fixture(scope="module")
def stack(tmp_path_factory, bundled_bellow):
    tmp = tmp_path_factory.mktemp("stack-toggle")
    src = first_layers(bundled_bellow(0.3), tmp / "bellow_toggle.gcode", LAYERS)
    with Stack(tmp, clp_options={"camera": "sim", "sim_preset": "good", "sim_seed": 1}) as st:
        st.upload(src)
        st.src = src
        yield st


def _print(st: Stack, during=None) -> dict:
    """Print the file once; `during(st)` runs while it prints. Returns the macro-state deltas."""
    before = st.macro_vars("_CLP_STATE")
    st.post("/printer/print/start", filename=st.src.name)
    if during:
        during(st)
    assert st.wait_print_state("complete", timeout=120) == "complete"
    after = st.macro_vars("_CLP_STATE")
    assert after["watchdog_releases"] == before["watchdog_releases"], "a hold was not answered by the component"
    return {k: after[k] - before[k] for k in ("captures", "wipes", "skipped")}


def _at_hold(st: Stack, layer: int) -> None:
    st.wait_until(lambda: (lambda v: v["held"] and v["pending"] == layer)(st.macro_vars("_CLP_STATE")),
                  timeout=60, every=0.02, what=f"the hold of layer {layer}")


def test_endpoint_disable_survives_kill_restart(stack):
    st = stack
    assert st.post("/server/clp/enable", enabled=False) == {"enabled": False, "applied_to_klipper": True}
    assert st.macro_vars("_CLP_STATE")["enabled"] is False
    st.restart_klippy("kill")
    assert st.macro_vars("_CLP_STATE")["enabled"] is False      # pushed from the database
    assert st.get("/server/clp/status")["enabled"] is False
    d = _print(st)
    assert d == {"captures": 0, "wipes": LAYERS, "skipped": LAYERS}


def test_console_enable_is_stored(stack):
    st = stack
    st.gcode("CLP_ENABLE")
    st.wait_until(lambda: st.get("/server/clp/status")["enabled"] is True, timeout=10, what="database to follow CLP_ENABLE")
    st.restart_klippy("kill")
    assert st.macro_vars("_CLP_STATE")["enabled"] is True
    d = _print(st)
    assert d == {"captures": LAYERS, "wipes": LAYERS, "skipped": 0}


def test_console_disable_mid_print_from_next_layer_and_survives_restart(stack):
    st = stack

    def disable_at_layer_2(st):
        _at_hold(st, 2)
        st.gcode("CLP_DISABLE")

    d = _print(st, disable_at_layer_2)
    # layer 2 was already held when CLP_DISABLE came: it finishes; layers 3.. are not held
    assert d == {"captures": 2, "wipes": LAYERS, "skipped": LAYERS - 2}
    st.wait_until(lambda: st.get("/server/clp/status")["enabled"] is False, timeout=10, what="database to follow CLP_DISABLE")
    st.restart_klippy("gcode")
    assert st.macro_vars("_CLP_STATE")["enabled"] is False
    assert st.get("/server/clp/status")["enabled"] is False


def test_endpoint_disable_mid_print_from_next_layer(stack):
    st = stack
    assert st.post("/server/clp/enable", enabled=True)["enabled"] is True

    def disable_at_layer_2(st):
        _at_hold(st, 2)
        assert st.post("/server/clp/enable", enabled=False)["applied_to_klipper"] is True

    d = _print(st, disable_at_layer_2)
    assert d == {"captures": 2, "wipes": LAYERS, "skipped": LAYERS - 2}
    assert st.get("/server/clp/status")["enabled"] is False


def test_enable_rejects_a_bad_value(stack):
    code, body = stack.http_error("POST", "/server/clp/enable", body={"enabled": "maybe"})
    assert code == 400


def test_user_pause_during_a_hold_is_theirs(stack):
    """The user presses pause while a layer is held: the component hands the print to
    them (nothing resumes it: not the component, not the watchdog); their RESUME goes on."""
    st = stack
    st.post("/server/clp/enable", enabled=True)
    pause0, resume0 = st.macro_vars("PAUSE")["ran"], st.macro_vars("RESUME")["ran"]
    before = st.macro_vars("_CLP_STATE")
    st.post("/printer/print/start", filename=st.src.name)
    _at_hold(st, 2)
    st.post("/printer/print/pause")
    st.wait_until(lambda: (st.get("/server/clp/status")["last_layer"] or {}).get("layer") == 2, timeout=30,
                  what="the component to finish layer 2")
    assert st.get("/server/clp/status")["last_layer"]["outcome"] == "user paused"
    time.sleep(1.5)
    v = st.macro_vars("_CLP_STATE")
    assert st.query("print_stats")["print_stats"]["state"] == "paused"
    assert v["held"] is False and v["handed"] == before["handed"] + 1 and v["retracted"] == 0.0
    assert st.macro_vars("PAUSE")["ran"] == pause0 + 1
    st.post("/printer/print/resume")
    assert st.wait_print_state("complete", timeout=60) == "complete"
    assert st.macro_vars("RESUME")["ran"] == resume0 + 1
    after = st.macro_vars("_CLP_STATE")
    assert after["captures"] - before["captures"] == LAYERS
    assert after["watchdog_releases"] == before["watchdog_releases"]


def test_cancel_during_a_hold_moves_nothing_after(stack):
    st = stack
    st.post("/server/clp/enable", enabled=True)
    st.post("/printer/print/start", filename=st.src.name)
    _at_hold(st, 2)
    st.post("/printer/print/cancel")
    assert st.wait_print_state("cancelled", "standby", timeout=30) in ("cancelled", "standby")
    st.wait_until(lambda: st.macro_vars("_CLP_STATE")["held"] is False, timeout=30, what="the hold to end")
    time.sleep(0.5)
    p1 = st.query("toolhead")["toolhead"]["position"]
    st.gcode("UPDATE_DELAYED_GCODE ID=_CLP_WATCHDOG DURATION=0.5")   # even a late watchdog finds nothing to do
    time.sleep(1.5)
    assert st.query("toolhead")["toolhead"]["position"] == p1
    assert st.query("print_stats")["print_stats"]["state"] in ("cancelled", "standby")


def test_moonraker_restart_during_a_hold_picks_it_up(stack):
    """Moonraker goes away while a layer is held (an update, a crash): the new one finds
    the held layer at start and answers it; the watchdog does not have to."""
    st = stack
    st.post("/server/clp/enable", enabled=True)
    before = st.macro_vars("_CLP_STATE")
    pause0 = st.macro_vars("PAUSE")["ran"]
    st.post("/printer/print/start", filename=st.src.name)
    _at_hold(st, 2)
    st.restart_moonraker()
    assert st.wait_print_state("complete", timeout=60) == "complete"
    after = st.macro_vars("_CLP_STATE")
    assert after["watchdog_releases"] == before["watchdog_releases"]
    assert after["captures"] - before["captures"] == LAYERS
    assert st.macro_vars("PAUSE")["ran"] == pause0
