"""The toggle on the real stack: POST /server/clp/enable and CLP_DISABLE /
CLP_ENABLE on the console take effect from the next layer; Moonraker's
database is the truth and is pushed to the macros whenever Klippy becomes
ready, so the setting survives a Klippy restart (process killed, or RESTART).
Klipper-side evidence: the [clp_hold] extra's status (`printer.clp_hold`: its
enabled flag and counters) and the macros' wipe counter; the user's own PAUSE /
RESUME (the real Mainsail client.cfg) counted through its `_CLIENT_VARIABLE` hooks.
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
    # sim_latency: each capture takes 1 s of wall-clock time (as a real camera takes its time),
    # so that a test acts while a layer is held
    with Stack(tmp, clp_options={"camera": "sim", "sim_preset": "good", "sim_seed": 1, "sim_latency": 1.0}) as st:
        st.upload(src)
        st.src = src
        yield st


def _counts(st: Stack) -> dict:
    h = st.hold()
    return {"captures": h["held"], "skipped": h["skipped"], "watchdog": h["watchdog"], "handed": h["handed"],
            "ended_early": h["ended_early"], "no_controller": h["no_controller"], "declined": h["declined"],
            "wipes": st.macro_vars("_CLP_STATE")["wipes"]}


def _print(st: Stack, during=None) -> dict:
    """Print the file once; `during(st)` runs while it prints. Returns the deltas of the
    extra's counters (captures: layers held) and of the wipe counter."""
    before = _counts(st)
    st.post("/printer/print/start", filename=st.src.name)
    if during:
        during(st)
    assert st.wait_print_state("complete", timeout=120) == "complete"
    after = _counts(st)
    assert after["watchdog"] == before["watchdog"], "a hold was not answered by the component"
    return {k: after[k] - before[k] for k in ("captures", "wipes", "skipped")}


def _at_hold(st: Stack, layer: int) -> None:
    st.wait_until(lambda: (lambda h: h["holding"] and h["layer"] == layer)(st.hold()),
                  timeout=60, every=0.02, what=f"the hold of layer {layer}")


def _report_layers(st: Stack) -> list[dict]:
    st.wait_until(lambda: (st.get("/server/clp/status")["print"] or {}).get("active") is False, timeout=30,
                  what="the report to be written")
    return st.get("/server/clp/report")["report"]["layers"]


def test_endpoint_disable_survives_kill_restart(stack):
    st = stack
    assert st.post("/server/clp/enable", enabled=False) == {"enabled": False, "applied_to_klipper": True}
    assert st.hold()["enabled"] is False
    st.restart_klippy("kill")
    assert st.hold()["enabled"] is False      # pushed from the database
    assert st.get("/server/clp/status")["enabled"] is False
    d = _print(st)
    assert d == {"captures": 0, "wipes": LAYERS, "skipped": LAYERS}
    # layers printed while disabled are in the report, as not inspected (disabled)
    layers = _report_layers(st)
    assert [l["index"] for l in layers] == list(range(1, LAYERS + 1))
    assert all(not l["judged"] and l["skipped"] == "disabled" for l in layers), layers


def test_console_enable_is_stored(stack):
    st = stack
    st.gcode("CLP_ENABLE")
    st.wait_until(lambda: st.get("/server/clp/status")["enabled"] is True, timeout=10, what="database to follow CLP_ENABLE")
    st.restart_klippy("kill")
    assert st.hold()["enabled"] is True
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
    assert st.hold()["enabled"] is False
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
    """The user presses pause while a layer is held: the hold ends at once and their
    PAUSE runs next (nothing resumes it: not the component, not the extra's watchdog);
    their RESUME goes on."""
    st = stack
    st.post("/server/clp/enable", enabled=True)
    user0 = st.user_runs()
    before = _counts(st)
    st.post("/printer/print/start", filename=st.src.name)
    _at_hold(st, 2)
    st.post("/printer/print/pause")
    st.wait_until(lambda: (st.get("/server/clp/status")["last_layer"] or {}).get("layer") == 2, timeout=30,
                  what="the component to finish layer 2")
    assert st.get("/server/clp/status")["last_layer"]["outcome"] == "ended early: a pause was requested"
    time.sleep(1.5)
    h = st.hold()
    assert st.query("print_stats")["print_stats"]["state"] == "paused"
    assert h["holding"] is False and h["last_outcome"] == "ended" and h["ended_early"] == before["ended_early"] + 1
    assert h["handed"] == before["handed"]            # the user's own pause, not an escalation
    assert st.user_runs()["pause"] == user0["pause"] + 1
    st.post("/printer/print/resume")
    assert st.wait_print_state("complete", timeout=60) == "complete"
    assert st.user_runs()["resume"] == user0["resume"] + 1
    after = _counts(st)
    assert after["captures"] - before["captures"] == LAYERS
    assert after["watchdog"] == before["watchdog"]


def test_cancel_during_a_hold_moves_nothing_after(stack):
    st = stack
    st.post("/server/clp/enable", enabled=True)
    before = _counts(st)
    st.post("/printer/print/start", filename=st.src.name)
    _at_hold(st, 2)
    st.post("/printer/print/cancel")
    assert st.wait_print_state("cancelled", "standby", timeout=30) in ("cancelled", "standby")
    st.wait_until(lambda: st.hold()["holding"] is False, timeout=30, what="the hold to end")
    time.sleep(0.5)
    p1 = st.query("toolhead")["toolhead"]["position"]
    time.sleep(1.5)
    assert st.query("toolhead")["toolhead"]["position"] == p1
    assert st.query("print_stats")["print_stats"]["state"] in ("cancelled", "standby")
    h = st.hold()
    assert h["last_outcome"] == "ended" and h["ended_early"] == before["ended_early"] + 1
    assert h["watchdog"] == before["watchdog"]


def test_moonraker_restart_during_a_hold_ends_it_and_the_print_goes_on(stack):
    """Moonraker goes away while a layer is held (an update, a crash): the component ends
    that hold as it stops (the extra's watchdog does not have to); a layer that comes while
    nobody answers is printed without a hold (no controller); none waits for the user, and
    the new Moonraker serves again."""
    st = stack
    st.post("/server/clp/enable", enabled=True)
    before = _counts(st)
    user0 = st.user_runs()
    st.post("/printer/print/start", filename=st.src.name)
    _at_hold(st, 2)
    st.restart_moonraker()
    assert st.wait_print_state("complete", timeout=60) == "complete"
    after = _counts(st)
    d = {k: after[k] - before[k] for k in after}
    # layer 2's hold ended as Moonraker went (its connection closed, or the component's
    # release as it stopped): never by the extra's watchdog
    assert d["watchdog"] == 0 and d["skipped"] == 0 and d["declined"] == 0
    assert d["captures"] + d["no_controller"] == LAYERS, d      # every layer held or gone by without a hold
    assert d["wipes"] == LAYERS
    assert st.user_runs() == user0
    assert st.hold()["holding"] is False
    # the new Moonraker's component serves the next print in full
    assert _print(st) == {"captures": LAYERS, "wipes": LAYERS, "skipped": 0}
