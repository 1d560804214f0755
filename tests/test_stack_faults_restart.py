"""Faults around a layer hold on the real stack (real Klippy + real Moonraker + the
[clp_klipper] component, `camera: sim` the only stand-in):

* Moonraker killed (SIGKILL) while a layer is held: the [clp_hold] extra sees the
  controller's connection close and ends the hold at once (measured over Klippy's
  own API socket, Moonraker being dead), the print goes on without an error; when
  Moonraker is back the component picks the print up at a later layer, continues
  its report folder and records the layers that went by as not judged (the gap);
* Klippy FIRMWARE_RESTART / RESTART typed during a hold: the component ends the
  hold as Moonraker announces the script, the restart runs next and the print
  ends (Klipper's choice), nothing moves afterwards, the component closes that
  print's report and the next print is inspected as usual;
* the user's PAUSE typed on the console during a hold: the hold ends, the user's
  real PAUSE runs next and the print stays paused until the user's RESUME.

`sim_latency` makes each capture take 1 s of wall-clock time, so the tests can act
during a hold.
"""
from __future__ import annotations

import json
import socket
import time

import pytest

from stack import Stack, first_layers, padded_layers

pytestmark = pytest.mark.stack

LAYERS = 5
WATCHDOG = 5.0
OPTIONS = {"camera": "sim", "sim_preset": "good", "sim_seed": 2, "sim_latency": 1.0}
HOLD_CFG = f"[clp_hold]\nwatchdog_timeout: {WATCHDOG}\n"


def klippy_query(st: Stack, objects: dict) -> dict:
    """objects/query straight on Klippy's API socket (works while Moonraker is down)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5)
        s.connect(str(st.data / "comms" / "klippy.sock"))
        s.sendall(json.dumps({"id": 1, "method": "objects/query", "params": {"objects": objects}}).encode() + b"\x03")
        buf = b""
        while not buf.endswith(b"\x03"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf.rstrip(b"\x03"))["result"]["status"]


@pytest.fixture(scope="module")
def stack(tmp_path_factory, bundled_bellow):
    tmp = tmp_path_factory.mktemp("stack-faults-restart")
    src = first_layers(bundled_bellow(0.3), tmp / "bellow_restart.gcode", LAYERS)
    with Stack(tmp, clp_options=OPTIONS, extra_printer_cfg=HOLD_CFG) as st:
        st.upload(src)
        st.src = src
        # each layer ~5 s of real time (file-output Klippy is far faster than a printer), so
        # that the print is still running when Moonraker comes back
        st.slow = padded_layers(src, tmp / "bellow_restart_slow.gcode", 100000)
        st.upload(st.slow)
        yield st


def _at_hold(st: Stack, layer: int) -> dict:
    return st.wait_until(lambda: (lambda h: h if h["holding"] and h["layer"] == layer else None)(st.hold()),
                         timeout=60, every=0.02, what=f"the hold of layer {layer}")


def _newest_job(st: Stack) -> dict:
    jobs = st.get("/server/history/list", limit=1)["jobs"]
    return jobs[0] if jobs else {}


def _closed(st: Stack, job_id: str | None = None) -> dict:
    return st.wait_until(lambda: (lambda p: p if p and not p.get("active") and (job_id is None or p.get("job_id") == job_id) else None)(
        st.get("/server/clp/status")["print"]), timeout=40, what="the component to close the print")


def test_moonraker_killed_during_a_hold(stack, record_property):
    st = stack
    user0 = st.user_runs()
    st.post("/printer/print/start", filename=st.slow.name)
    held = _at_hold(st, 2)
    hold = held["hold"]
    t_kill = time.monotonic()
    st.moonraker.kill()                      # SIGKILL: no close(), no goodbye to Klipper
    st.moonraker.wait(10)

    def released():
        s = klippy_query(st, {"clp_hold": ["holding", "hold", "last_outcome"], "print_stats": ["state"]})
        h = s["clp_hold"]
        return (h, s["print_stats"]["state"]) if not h["holding"] or h["hold"] != hold else None

    h, state = st.wait_until(released, timeout=WATCHDOG + 15, every=0.02, what="the extra to end the hold")
    release_s = time.monotonic() - t_kill
    assert state in ("printing", "paused"), state       # no Klipper error ended the print
    assert h["last_outcome"] == "controller gone" or h["hold"] != hold
    time.sleep(1.0)                                      # let the print go on while Moonraker is away
    t_start = time.monotonic()
    st.start_moonraker()
    st.wait_ready()
    back_s = time.monotonic() - t_start
    record_property("watchdog_release_s", round(release_s, 2))
    record_property("moonraker_back_s", round(back_s, 2))
    print(f"\nthe hold ended {release_s:.2f} s after Moonraker was killed (watchdog {WATCHDOG:g} s not needed); "
          f"component ready {back_s:.2f} s after Moonraker was started again")
    assert release_s < WATCHDOG
    # (Moonraker's history calls this job "interrupted": it was not there to see it end)
    assert st.wait_print_state("complete", timeout=90) == "complete"
    p = _closed(st)
    rep = json.load(open(st.data / "clp" / "reports" / p["report"] / "report.json"))
    layers = {l["index"]: l for l in rep["layers"]}
    assert sorted(layers) == list(range(1, LAYERS + 1)), sorted(layers)
    gap = [n for n, l in layers.items() if (l.get("error") or "").startswith("no record")]
    assert 2 in gap and all(not layers[n]["judged"] for n in gap)
    assert layers[LAYERS]["judged"], layers[LAYERS]        # picked up again before the end
    assert rep.get("rejoined")
    assert st.user_runs()["pause"] == user0["pause"]


@pytest.mark.parametrize("how", ["FIRMWARE_RESTART", "RESTART"])
def test_klippy_restart_during_a_hold(stack, how):
    st = stack
    st.post("/printer/print/start", filename=st.src.name)
    _at_hold(st, 2)
    job_id = st.wait_until(lambda: _newest_job(st).get("job_id"), timeout=10, what="the job")
    try:
        st.gcode(how, timeout=10)
    except Exception:  # noqa: BLE001 - Klippy goes away while answering
        pass
    st.wait_until(lambda: not st._moonraker_sees_klippy(), timeout=30, what="Klippy to restart")
    st.wait_ready()
    p = _closed(st, job_id)
    h = st.hold()
    assert h["holding"] is False and h["holds"] == 0       # a new Klippy: nothing held, nothing to resume
    state = st.query("print_stats")["print_stats"]["state"]
    assert state in ("standby", "error", "cancelled"), state
    pos = st.query("toolhead")["toolhead"]["position"]
    time.sleep(WATCHDOG + 1.0)                             # a stale watchdog or a late release would move now
    assert st.query("toolhead")["toolhead"]["position"] == pos
    assert st.query("print_stats")["print_stats"]["state"] == state
    # the component is itself again: the next print is held and answered layer by layer
    before = st.hold()
    st.post("/printer/print/start", filename=st.src.name)
    job = st.wait_until(lambda: (lambda j: j if j.get("job_id") != job_id and j.get("status") not in (None, "in_progress") else None)(
        _newest_job(st)), timeout=90, every=0.25, what="the next print to end")
    assert job["status"] == "completed"
    after = st.hold()
    assert after["held"] - before["held"] == LAYERS and after["watchdog"] == before["watchdog"]


def test_console_pause_during_a_hold_wins(stack):
    """PAUSE from the console (what a runout sensor's pause_on_runout runs), not the API."""
    st = stack
    user0 = st.user_runs()
    before = st.hold()
    st.post("/printer/print/start", filename=st.src.name)
    _at_hold(st, 2)
    t = time.monotonic()
    st.gcode("PAUSE")
    waited = time.monotonic() - t
    assert waited < 1.0, f"the console PAUSE waited {waited:.2f} s"
    st.wait_until(lambda: (st.get("/server/clp/status")["last_layer"] or {}).get("layer") == 2, timeout=30,
                  what="the component to finish layer 2")
    assert st.get("/server/clp/status")["last_layer"]["outcome"].startswith("ended early: PAUSE")
    pos = st.query("toolhead")["toolhead"]["position"]
    time.sleep(WATCHDOG + 1.5)                              # nothing of ours moves or resumes it
    h = st.hold()
    assert st.query("print_stats")["print_stats"]["state"] == "paused"
    assert st.query("toolhead")["toolhead"]["position"] == pos
    assert h["holding"] is False and h["watchdog"] == before["watchdog"]
    assert st.user_runs()["pause"] == user0["pause"] + 1
    st.gcode("RESUME")
    assert st.wait_print_state("complete", timeout=60) == "complete"
    assert st.user_runs()["resume"] == user0["resume"] + 1
