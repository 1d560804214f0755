"""The [clp_hold] extra and macros/clp.cfg on real Klippy (file-output mode) through
real Moonraker, with no [clp_klipper] component: the test itself plays the controller
(a Moonraker agent that registers the hold's remote method and drives the hold through
Klipper's endpoints as Moonraker passes them on), or its absence. The user's macros are
the real Fluidd client.cfg (PAUSE_BASE / RESUME_BASE renames, parking).

* no controller -> CAPTURE_LAYER never holds (the print just runs), said once;
* a controller that never answers -> no hold, nothing moves; one that goes silent ->
  the watchdog ends the hold; one that never lets go -> max_hold ends it;
* blocks run in order inside the hold; an error in one goes back to the controller and
  never ends the print; a stale hold id is refused;
* the user's own PAUSE/RESUME never run for a hold;
* WIPE_Z moves exactly like clp_klipper.gcode.wipe.wipe_stroke_from_params;
* bad parameters are rejected with a clear error.
"""
from __future__ import annotations

import itertools
import json
import queue
import re
import threading
import time

import pytest

from stack import Stack, first_layers

pytestmark = pytest.mark.stack

LAYERS = 4
HOLD_CFG = "[clp_hold]\nwatchdog_timeout: 2\nstart_timeout: 1\nmax_hold: 10\n"


class FakeController:
    """A Moonraker agent answering `clp_hold_begin` as the test says (a stand-in for the
    component, so the extra's own guarantees are checked alone)."""

    def __init__(self, st: Stack):
        from websockets.sync.client import connect

        self.calls: "queue.Queue[dict]" = queue.Queue()
        self.ids = itertools.count(100)
        self.answers: dict[int, dict] = {}
        self.cv = threading.Condition()
        self._cm = connect(st.url.replace("http://", "ws://") + "/websocket", open_timeout=10)
        self.ws = self._cm.__enter__()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        self.call("server.connection.identify", {"client_name": "clp-test-controller", "version": "0",
                                                 "type": "agent", "url": "https://example.invalid"})
        log = st.data / "logs" / "klippy.log"
        n = log.read_text(errors="replace").count("remote method 'clp_hold_begin'")
        # the previous controller's method may still be registered while Moonraker drops its
        # connection ("already registered"): try again, as clp agent does
        for _ in range(40):
            if "error" not in self.call("connection.register_remote_method", {"method_name": "clp_hold_begin"}):
                break
            time.sleep(0.25)
        # Moonraker registers it with Klippy on a task of its own: wait until Klippy has it
        st.wait_until(lambda: log.read_text(errors="replace").count("remote method 'clp_hold_begin'") > n,
                      timeout=20, what="Klippy to know the controller's remote method")

    def _run(self) -> None:
        try:
            for raw in self.ws:
                msg = json.loads(raw)
                if msg.get("method") == "clp_hold_begin":
                    self.calls.put(msg.get("params") or {})
                elif "id" in msg and "method" not in msg:
                    with self.cv:
                        self.answers[msg["id"]] = msg
                        self.cv.notify_all()
        except Exception:  # noqa: BLE001 - closed
            pass

    def call(self, method: str, params: dict, timeout: float = 30.0) -> dict:
        rid = next(self.ids)
        self.ws.send(json.dumps({"jsonrpc": "2.0", "method": method, "params": params, "id": rid}))
        with self.cv:
            self.cv.wait_for(lambda: rid in self.answers, timeout)
            return self.answers.pop(rid)

    def hold(self, method: str, begin: dict, **params) -> dict:
        return self.call(f"printer.clp_hold.{method}", {"hold": begin["hold"], "token": begin["token"], **params})

    def next_begin(self, timeout: float = 30.0) -> dict:
        return self.calls.get(timeout=timeout)

    def close(self) -> None:
        self._cm.__exit__(None, None, None)
        self._thread.join(5)


@pytest.fixture(scope="module")
def stack(tmp_path_factory, bundled_bellow):
    from clp_klipper.gcode.prepare import prepare_file

    tmp = tmp_path_factory.mktemp("stack-macros")
    with Stack(tmp, with_component=False, client="fluidd", extra_printer_cfg=HOLD_CFG) as st:
        src = first_layers(bundled_bellow(0.3), st.data / "gcodes" / "bellow_macros.gcode", LAYERS)
        prepare_file(src, keep_original=False)
        st.src = src
        yield st


def _said(st: Stack, n: int = 400) -> list[str]:
    return [m["message"] for m in st.gcode_store(n) if m["type"] == "response"]


def test_without_controller_no_hold(stack):
    st = stack
    base = st.hold()
    st.post("/printer/print/start", filename=st.src.name)
    assert st.wait_print_state("complete", timeout=60) == "complete"
    h = st.hold()
    assert h["held"] == base["held"] and h["no_controller"] - base["no_controller"] == LAYERS
    assert st.macro_vars("_CLP_STATE")["wipes"] >= LAYERS
    assert sum("no clp controller is connected" in m for m in _said(st)) == 1   # said once, not per layer


def test_controller_that_never_answers_holds_nothing(stack):
    st = stack
    ctl = FakeController(st)
    try:
        base, user0 = st.hold(), st.user_runs()
        st.post("/printer/print/start", filename=st.src.name)
        begins = [ctl.next_begin() for _ in range(LAYERS)]       # never accepted
        assert [b["layer"] for b in begins] == list(range(1, LAYERS + 1))
        assert len({b["token"] for b in begins}) == LAYERS and all(len(b["token"]) >= 32 for b in begins)
        assert st.wait_print_state("complete", timeout=60) == "complete"
        h = st.hold()
        assert h["held"] == base["held"] and h["no_controller"] - base["no_controller"] == LAYERS
        assert h["extruded"] == base["extruded"]                 # no hold: nothing ran
        assert sum("did not answer within 1.0 s" in m for m in _said(st)) == LAYERS
        assert st.user_runs() == user0
    finally:
        ctl.close()


def test_blocks_in_order_errors_stay_in_the_hold_watchdog_and_cap(stack):
    st = stack
    ctl = FakeController(st)
    try:
        base, user0 = st.hold(), st.user_runs()
        st.post("/printer/print/start", filename=st.src.name)

        # layer 1: two blocks in order, a refused one, then release with the layer's line
        b = ctl.next_begin()
        assert ctl.hold("accept", b, inspect=True)["result"]["accepted"] is True
        q = st.query("print_stats", "clp_hold")
        assert q["print_stats"]["state"] == "printing" and q["clp_hold"]["holding"] is True
        assert ctl.hold("run", b, script="G91\nG1 X5 F6000\nG90")["result"]["ok"] is True
        x1 = st.query("gcode_move")["gcode_move"]["gcode_position"][0]
        assert "result" in ctl.hold("run", b, script="G91\nG1 X-5 F6000\nG90")
        x2 = st.query("gcode_move")["gcode_move"]["gcode_position"][0]
        assert x2 == pytest.approx(x1 - 5, abs=1e-6)
        bad = ctl.hold("run", b, script="G1 X9999 F6000")
        assert "error" in bad and "out of range" in bad["error"]["message"].lower()
        assert st.query("print_stats")["print_stats"]["state"] == "printing"      # the print goes on
        stale = ctl.call("printer.clp_hold.run", {"hold": b["hold"] - 1, "token": b["token"], "script": "G1 X1"})
        assert "error" in stale and "not active" in stale["error"]["message"]
        ctl.hold("release", b, outcome="released", message="layer 1: test controller, clean")

        # layer 2: accepted, then silent -> the watchdog (2 s) ends it
        b = ctl.next_begin()
        ctl.hold("accept", b, inspect=True)
        t0 = time.monotonic()
        st.wait_until(lambda: st.hold()["hold"] != b["hold"] or not st.hold()["holding"], timeout=20, what="watchdog")
        assert time.monotonic() - t0 == pytest.approx(2.0, abs=1.5)
        late = ctl.hold("run", b, script="G1 X1")
        assert "error" in late

        # layer 3: kept alive for ever -> max_hold (10 s) ends it
        b = ctl.next_begin()
        ctl.hold("accept", b, inspect=True)
        t0 = time.monotonic()
        while st.hold()["holding"] and time.monotonic() - t0 < 30:
            ctl.hold("keepalive", b)
            time.sleep(0.5)
        assert time.monotonic() - t0 == pytest.approx(10.0, abs=2.5)

        # layer 4: declined -> no hold
        b = ctl.next_begin()
        ctl.hold("accept", b, inspect=False, reason="test: no camera")
        assert st.wait_print_state("complete", timeout=60) == "complete"
        h = st.hold()
        assert h["held"] - base["held"] == 3 and h["watchdog"] - base["watchdog"] == 1
        assert h["cap"] - base["cap"] == 1 and h["declined"] - base["declined"] == 1
        said = _said(st)
        assert any(m == "clp: layer 1: test controller, clean" for m in said)
        assert any("no word from the controller for 2 s" in m for m in said)
        assert any("reached max_hold" in m for m in said)
        assert st.user_runs() == user0                            # Fluidd's PAUSE/RESUME never ran
        # the hold gave back what it changed: the file's modes and E coordinate
        assert st.query("pause_resume")["pause_resume"]["is_paused"] is False
    finally:
        ctl.close()


def test_hand_over_runs_the_users_pause(stack):
    st = stack
    ctl = FakeController(st)
    try:
        user0 = st.user_runs()
        st.post("/printer/print/start", filename=st.src.name)
        b = ctl.next_begin()
        ctl.hold("accept", b, inspect=True)
        ctl.hold("release", b, outcome="handed", message="layer 1: 9 defects left - test: the print is paused")
        assert st.wait_print_state("paused", timeout=30) == "paused"
        assert st.user_runs()["pause"] == user0["pause"] + 1       # the user's own PAUSE (parks)
        assert st.hold()["handed"] >= 1
        st.post("/printer/print/resume")
        for _ in range(LAYERS - 1):
            b = ctl.next_begin()
            ctl.hold("accept", b, inspect=False, reason="test")
        assert st.wait_print_state("complete", timeout=60) == "complete"
        assert st.user_runs()["resume"] == user0["resume"] + 1
    finally:
        ctl.close()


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
    ("CLP_SET ENABLE=7", "ENABLE"),
])
def test_bad_parameters_rejected(stack, cmd, words):
    code, body = stack.http_error("POST", "/printer/gcode/script", body={"script": cmd})
    assert code == 400 and words in body, body


def test_public_macros_have_descriptions_and_commands_help(stack):
    cfg = stack.query("configfile")["configfile"]["settings"]
    for name in ("capture_layer", "wipe_z", "clp_enable", "clp_disable", "clp_status"):
        assert cfg[f"gcode_macro {name}"]["description"].startswith("clp:")
    helps = stack.get("/printer/gcode/help")
    assert helps["CLP_HOLD"].startswith("clp:") and helps["CLP_SET"].startswith("clp:")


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
