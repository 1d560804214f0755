"""`clp agent` end to end on the real stack: real Klippy + real Moonraker with NO
[clp_klipper] component; the controller runs in a separate process (`clp agent
--moonraker ws://.../websocket`), a Moonraker agent over the websocket. `camera:
sim` is the only stand-in (no camera here).

* it identifies as an agent, registers the [clp_hold] extra's remote method
  (clp_hold_begin) with Moonraker, and answers every layer hold;
* status / enable / report / image are agent methods reached through Moonraker's
  POST /server/extensions/request; each layer is an agent event (notify_agent_event);
* Moonraker restarted while a layer is held: the hold ends as the connection goes
  (not by the extra's watchdog), layers that end meanwhile are printed without a
  hold, the agent reconnects and holds the next ones, the print completes, and the
  report keeps every layer (those that went by while it was away as a gap);
* the user's pause during a hold: Moonraker does not tell an agent (its
  pause_requested event is internal), so the pause waits for the hold (the extra
  keeps the G-code queue) and wins right after it; nothing of ours moves after;
* Ctrl-C / SIGTERM stops it cleanly (exit 0).
"""
from __future__ import annotations

import base64
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

from stack import REPO, Stack, first_layers

pytestmark = pytest.mark.stack

LAYERS = 5
WATCHDOG = 5


def _agent_ready(st: Stack) -> bool:
    """Moonraker lists the agent, and the agent has seen Klippy ready (after registering
    the extra's remote method: the next layer is answered)."""
    try:
        agents = st.get("/server/extensions/list")["agents"]
        if not any(a.get("name") == "clp_klipper" for a in agents):
            return False
        status = call(st, "status")
    except Exception:  # noqa: BLE001 - Moonraker restarting
        return False
    return bool(status.get("klippy_ready")) and bool(status.get("hold_extra_loaded")) and status["agent"]["connected"]


def call(st: Stack, method: str, **args):
    return st.post("/server/extensions/request", agent="clp_klipper", method=method, arguments=args)


@pytest.fixture(scope="module")
def rig(tmp_path_factory, bundled_bellow):
    from clp_klipper.gcode.prepare import prepare_file

    tmp = tmp_path_factory.mktemp("stack-agent")
    with Stack(tmp, with_component=False, extra_printer_cfg=f"[clp_hold]\nwatchdog_timeout: {WATCHDOG}\n") as st:
        src = first_layers(bundled_bellow(0.3), st.data / "gcodes" / "bellow_agent.gcode", LAYERS)
        prepare_file(src, keep_original=False)
        # The same print with a PAUSE in the file after layer 3 (as a filament change would):
        # file-output mode prints the rest of a file at once, where a real printer takes
        # minutes per layer; the test resumes it once the agent is back.
        slow = st.data / "gcodes" / "bellow_agent_slow.gcode"
        slow.write_text(re.sub(r"(\nWIPE_Z LAYER=3 [^\n]*\n)", r"\1PAUSE\n", src.read_text(), count=1))
        assert slow.read_text().count("\nPAUSE\n") == 1
        log = open(tmp / "agent.log", "wb")
        cmd = [sys.executable, "-m", "clp_klipper.cli", "agent", "--moonraker", f"ws://127.0.0.1:{st.port}/websocket",
               "--data", str(tmp / "agent"), "-v",
               "-o", "camera=sim", "-o", "sim_preset=poor", "-o", "sim_seed=3",
               # each capture takes 0.4 s of wall-clock time, as a real camera takes its time: a clean
               # hold now ends in ~0.2 s, quicker than the tests' polls of the extra's status (Klippy
               # answers those on its 0.25 s tick), which could then miss the hold they wait for
               "-o", "sim_latency=0.4"]
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=str(REPO))
        try:
            st.wait_until(lambda: proc.poll() is None and _agent_ready(st), timeout=60, every=0.1,
                          what="the agent to connect" + (tmp / "agent.log").read_text(errors="replace")[-2000:])
            yield {"st": st, "proc": proc, "src": src, "slow": slow, "connect_s": time.monotonic() - t0,
                   "log": tmp / "agent.log"}
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()
            log.close()


COUNTS = ("held", "watchdog", "skipped", "no_controller", "declined", "ended_early")


def _at_hold(st: Stack, layer: int) -> dict:
    return st.wait_until(lambda: (lambda h: h if h["holding"] and h["layer"] == layer else None)(st.hold()),
                         timeout=60, every=0.02, what=f"the hold of layer {layer}")


def _print(st: Stack, name: str, during=None) -> dict:
    """Print `name`; the deltas of the [clp_hold] extra's counters (held: layers held)."""
    before = st.hold()
    st.post("/printer/print/start", filename=name)
    if during:
        during(st)
    assert st.wait_print_state("complete", timeout=120) == "complete"
    st.wait_until(lambda: (call(st, "status")["print"] or {}).get("active") is False, timeout=30,
                  what="the agent to close the print")
    after = st.hold()
    assert after["holding"] is False
    return {k: after[k] - before[k] for k in COUNTS}


def test_agent_answers_every_layer_and_offers_its_methods(rig, record_property):
    st = rig["st"]
    record_property("agent_connect_s", round(rig["connect_s"], 2))
    events = st.listen("notify_agent_event")
    d = _print(st, rig["src"].name)
    events.close()
    assert d == {"held": LAYERS, "watchdog": 0, "skipped": 0, "no_controller": 0, "declined": 0, "ended_early": 0}
    assert st.hold()["last_outcome"] == "released"
    status = call(st, "status")
    assert status["agent"]["connected"] is True and status["klippy_ready"] is True
    assert status["print"]["filename"] == rig["src"].name and status["print"]["preflight"]["ok"]
    rep = call(st, "report")["report"]
    assert [l["index"] for l in rep["layers"]] == list(range(1, LAYERS + 1))
    assert any(l["judged"] for l in rep["layers"])
    n = next(l["index"] for l in rep["layers"] if l["frames"])
    img = call(st, "image", layer=n, kind="raw")
    assert img["content_type"] == "image/jpeg" and base64.b64decode(img["data"])[:2] == b"\xff\xd8"
    layer_events = [e for p in events.items for e in p if e.get("agent") == "clp_klipper" and e.get("event") == "clp_layer"]
    assert [e["data"]["layer"] for e in layer_events] == list(range(1, LAYERS + 1))
    # enable/disable reach the extra; a bad method and a bad argument are clear errors
    assert call(st, "enable", enabled=False) == {"enabled": False, "applied_to_klipper": True}
    assert st.hold()["enabled"] is False
    assert call(st, "enable", enabled=True)["enabled"] is True
    assert st.hold()["enabled"] is True
    # (Moonraker 0.11 drops an agent's JSON-RPC error message: failures come back as {"error", "code"})
    bad = call(st, "reboot")
    assert bad["code"] == 404 and "unknown method 'reboot'" in bad["error"] and "status" in bad["error"]
    bad = call(st, "enable", enabled="maybe")
    assert bad["code"] == 400 and "enabled" in bad["error"]
    assert call(st, "image", layer=999, kind="raw")["code"] == 404


def test_agent_reconnects_after_moonraker_restart_mid_hold(rig, record_property):
    st = rig["st"]
    timing = {}

    def restart_at_layer_2(st):
        _at_hold(st, 2)
        t = time.monotonic()
        st.restart_moonraker()
        st.wait_until(lambda: _agent_ready(st), timeout=60, every=0.05, what="the agent to reconnect")
        timing["reconnect_s"] = time.monotonic() - t
        # layer 3 went by while nobody answered; the file's PAUSE after it waits for us
        assert st.wait_print_state("paused", timeout=30) == "paused"
        st.post("/printer/print/resume")

    d = _print(st, rig["slow"].name, restart_at_layer_2)
    record_property("agent_reconnect_s", round(timing["reconnect_s"], 2))
    print(f"\nagent connected {rig['connect_s']:.2f} s after start; back {timing['reconnect_s']:.2f} s after "
          f"Moonraker's restart began (stop + start + Klippy ready + agent identified)")
    # every layer was held (and its hold ended) or went by without a hold while nobody was
    # there; layer 2's hold ended with the connection, never by the extra's watchdog
    assert d["watchdog"] == 0 and d["skipped"] == 0 and d["declined"] == 0, d
    assert d["held"] + d["no_controller"] == LAYERS and d["no_controller"] >= 1, d
    assert st.hold()["last_outcome"] == "released"          # the last layers: the agent, back
    status = call(st, "status")
    assert status["agent"]["connects"] >= 2
    rep = call(st, "report")["report"]
    idx = [l["index"] for l in rep["layers"]]
    assert sorted(set(idx)) == list(range(1, LAYERS + 1)), rep["layers"]
    assert idx == sorted(idx)
    layers = {l["index"]: l for l in rep["layers"]}
    # layer 2 (its hold cut by the disconnect) is recorded whether or not its inspection was done
    assert not layers[3]["judged"] and "not running" in layers[3]["error"], layers[3]   # went by: the gap
    assert layers[4]["judged"] and layers[5]["judged"]


def test_user_pause_during_a_hold_wins_under_the_agent(rig):
    """Moonraker's pause_requested event is internal: the agent is not told. The user's
    PAUSE waits for the hold (the extra keeps the G-code queue) and runs right after it,
    before the next layer; nothing of ours moves after, and nothing resumes it."""
    st = rig["st"]
    user0 = st.user_runs()
    before = st.hold()
    st.post("/printer/print/start", filename=rig["src"].name)
    _at_hold(st, 2)
    # the pause request itself waits for the hold (Moonraker runs PAUSE as G-code)
    th = threading.Thread(target=lambda: st.post("/printer/print/pause"), daemon=True)
    th.start()
    assert st.wait_print_state("paused", timeout=30) == "paused"
    th.join(10)
    h = st.hold()
    assert h["holding"] is False and h["layer"] == 2 and h["holds"] == before["holds"] + 2   # no hold of layer 3
    assert h["last_outcome"] == "released" and h["ended_early"] == before["ended_early"]
    assert h["watchdog"] == before["watchdog"]
    assert st.user_runs()["pause"] == user0["pause"] + 1
    st.wait_until(lambda: (call(st, "status")["last_layer"] or {}).get("layer") == 2, timeout=30,
                  what="the agent to finish layer 2")
    assert call(st, "status")["last_layer"]["outcome"] == "released"     # its layer, done as usual
    parked = st.query("toolhead")["toolhead"]["position"]
    time.sleep(WATCHDOG + 1.0)
    assert st.query("print_stats")["print_stats"]["state"] == "paused"
    assert st.query("toolhead")["toolhead"]["position"] == parked
    assert st.hold()["holds"] == h["holds"]
    st.post("/printer/print/resume")
    assert st.wait_print_state("complete", timeout=60) == "complete"
    assert st.user_runs()["resume"] == user0["resume"] + 1
    after = st.hold()
    assert after["held"] - before["held"] == LAYERS and after["watchdog"] == before["watchdog"]


def test_agent_stops_cleanly(rig):
    proc = rig["proc"]
    proc.send_signal(signal.SIGINT)
    assert proc.wait(20) == 0
    st = rig["st"]
    st.wait_until(lambda: not any(a.get("name") == "clp_klipper" for a in st.get("/server/extensions/list")["agents"]),
                  timeout=10, what="Moonraker to drop the agent")
    assert st.hold()["controller"] is False      # said goodbye to the extra: no more holds
    # Moonraker keeps the agent's remote method registered with Klippy: without the goodbye
    # every layer would wait the extra's start_timeout with the nozzle on the part. With it,
    # the next print's layers are not held and nothing waits.
    before = st.hold()
    st.post("/printer/print/start", filename=rig["src"].name)
    assert st.wait_print_state("complete", timeout=120) == "complete"
    after = st.hold()
    assert after["no_controller"] - before["no_controller"] == LAYERS
    assert after["held"] == before["held"] and after["last_outcome"] == "no controller"
    assert after["last_duration"] < 0.5


def test_api_key_is_sent_and_a_wrong_one_is_said(rig, tmp_path):
    """Moonraker checks a key it is given even from a trusted address: the right key
    connects, a wrong one is refused with a clear line (and the agent keeps trying)."""
    st = rig["st"]
    key = st.get("/access/api_key")

    def start(k, name):
        log = open(tmp_path / f"{name}.log", "wb")
        cmd = [sys.executable, "-m", "clp_klipper.cli", "agent", "--moonraker", f"ws://127.0.0.1:{st.port}/websocket",
               "--data", str(tmp_path / name), "--api-key", k, "-o", "camera=sim"]
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=str(REPO)), log

    bad, log = start("0" * 32, "bad")
    try:
        st.wait_until(lambda: "refused the agent" in (tmp_path / "bad.log").read_text(errors="replace"), timeout=30,
                      what="the refusal")
        text = (tmp_path / "bad.log").read_text(errors="replace")
        assert bad.poll() is None and "Traceback" not in text
        assert not _agent_ready(st)
    finally:
        bad.send_signal(signal.SIGTERM)
        bad.wait(20)
        log.close()
    good, log = start(key, "good")
    try:
        st.wait_until(lambda: _agent_ready(st), timeout=30, what="the agent with the right key")
    finally:
        good.send_signal(signal.SIGTERM)
        assert good.wait(20) == 0
        log.close()
