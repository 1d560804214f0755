"""`clp agent` end to end on the real stack: real Klippy + real Moonraker with NO
[clp_klipper] component; the controller runs in a separate process (`clp agent
--moonraker ws://.../websocket`), a Moonraker agent over the websocket. `camera:
sim` is the only stand-in (no camera here).

* it identifies as an agent, connects the macros, and answers every layer hold;
* status / enable / report / image are agent methods reached through Moonraker's
  POST /server/extensions/request; each layer is an agent event (notify_agent_event);
* Moonraker restarted while a layer is held: the agent reconnects, no hold is left
  (its own answer or Klipper's watchdog), the print completes, and the report
  keeps every layer;
* the user's pause during a hold wins (seen in the console stream);
* Ctrl-C / SIGTERM stops it cleanly (exit 0).
"""
from __future__ import annotations

import base64
import signal
import subprocess
import sys
import time

import pytest

from stack import REPO, Stack, first_layers

pytestmark = pytest.mark.stack

LAYERS = 5
WATCHDOG = 5


def _agent_ready(st: Stack) -> bool:
    try:
        agents = st.get("/server/extensions/list")["agents"]
    except Exception:  # noqa: BLE001 - Moonraker restarting
        return False
    return any(a.get("name") == "clp_klipper" for a in agents) and bool(st.macro_vars("_CLP_STATE").get("controller"))


def call(st: Stack, method: str, **args):
    return st.post("/server/extensions/request", agent="clp_klipper", method=method, arguments=args)


@pytest.fixture(scope="module")
def rig(tmp_path_factory, bundled_bellow):
    from clp_klipper.gcode.prepare import prepare_file

    tmp = tmp_path_factory.mktemp("stack-agent")
    with Stack(tmp, with_component=False) as st:
        src = first_layers(bundled_bellow(0.3), st.data / "gcodes" / "bellow_agent.gcode", LAYERS)
        prepare_file(src, keep_original=False)
        log = open(tmp / "agent.log", "wb")
        cmd = [sys.executable, "-m", "clp_klipper.cli", "agent", "--moonraker", f"ws://127.0.0.1:{st.port}/websocket",
               "--data", str(tmp / "agent"), "--watchdog-timeout", str(WATCHDOG), "-v",
               "-o", "camera=sim", "-o", "sim_preset=poor", "-o", "sim_seed=3"]
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=str(REPO))
        try:
            st.wait_until(lambda: proc.poll() is None and _agent_ready(st), timeout=60, every=0.1,
                          what="the agent to connect" + (tmp / "agent.log").read_text(errors="replace")[-2000:])
            yield {"st": st, "proc": proc, "src": src, "connect_s": time.monotonic() - t0, "log": tmp / "agent.log"}
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()
            log.close()


def _print(st: Stack, name: str, during=None) -> dict:
    before = st.macro_vars("_CLP_STATE")
    st.post("/printer/print/start", filename=name)
    if during:
        during(st)
    assert st.wait_print_state("complete", timeout=120) == "complete"
    st.wait_until(lambda: (call(st, "status")["print"] or {}).get("active") is False, timeout=30,
                  what="the agent to close the print")
    after = st.macro_vars("_CLP_STATE")
    return {k: after[k] - before[k] for k in ("captures", "watchdog_releases", "skipped", "released")}


def test_agent_answers_every_layer_and_offers_its_methods(rig, record_property):
    st = rig["st"]
    record_property("agent_connect_s", round(rig["connect_s"], 2))
    events = st.listen("notify_agent_event")
    d = _print(st, rig["src"].name)
    events.close()
    assert d["captures"] == LAYERS and d["watchdog_releases"] == 0 and d["skipped"] == 0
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
    # enable/disable reach the macros; a bad method and a bad argument are clear errors
    assert call(st, "enable", enabled=False) == {"enabled": False, "applied_to_klipper": True}
    assert st.macro_vars("_CLP_STATE")["enabled"] is False
    assert call(st, "enable", enabled=True)["enabled"] is True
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
        st.wait_until(lambda: (lambda v: v["held"] and v["pending"] == 2)(st.macro_vars("_CLP_STATE")),
                      timeout=60, every=0.02, what="the hold of layer 2")
        t = time.monotonic()
        st.restart_moonraker()
        st.wait_until(lambda: _agent_ready(st), timeout=60, every=0.05, what="the agent to reconnect")
        timing["reconnect_s"] = time.monotonic() - t

    d = _print(st, rig["src"].name, restart_at_layer_2)
    record_property("agent_reconnect_s", round(timing["reconnect_s"], 2))
    print(f"\nagent connected {rig['connect_s']:.2f} s after start; back {timing['reconnect_s']:.2f} s after "
          f"Moonraker's restart began (stop + start + Klippy ready + agent identified)")
    assert d["captures"] == LAYERS and d["released"] == LAYERS     # every hold ended, by the agent or the watchdog
    v = st.macro_vars("_CLP_STATE")
    assert v["held"] is False and v["pending"] == 0
    status = call(st, "status")
    assert status["agent"]["connects"] >= 2
    rep = call(st, "report")["report"]
    idx = [l["index"] for l in rep["layers"]]
    assert sorted(set(idx)) == list(range(1, LAYERS + 1)) and idx == sorted(idx)
    # a layer cut by the disconnect and picked up again after it has both records: the cut
    # attempt (its error says why) and the one that finished
    for n in {i for i in idx if idx.count(i) > 1}:
        cut, done = [l for l in rep["layers"] if l["index"] == n][:2]
        assert cut["error"] and not cut["judged"], cut
    assert rep["layers"][-1]["judged"]


def test_user_pause_during_a_hold_wins_under_the_agent(rig):
    """The agent has no Moonraker-internal pause event: it sees the pause in the console
    stream (notify_gcode_response) and hands the print over; nothing resumes it."""
    st = rig["st"]
    st.post("/printer/print/start", filename=rig["src"].name)
    st.wait_until(lambda: (lambda v: v["held"] and v["pending"] == 2)(st.macro_vars("_CLP_STATE")),
                  timeout=60, every=0.02, what="the hold of layer 2")
    st.post("/printer/print/pause")
    st.wait_until(lambda: (call(st, "status")["last_layer"] or {}).get("layer") == 2, timeout=30,
                  what="the agent to finish layer 2")
    assert call(st, "status")["last_layer"]["outcome"] == "user paused"
    time.sleep(WATCHDOG + 1.0)
    assert st.query("print_stats")["print_stats"]["state"] == "paused"
    assert st.macro_vars("_CLP_STATE")["held"] is False
    st.post("/printer/print/resume")
    assert st.wait_print_state("complete", timeout=60) == "complete"


def test_agent_stops_cleanly(rig):
    proc = rig["proc"]
    proc.send_signal(signal.SIGINT)
    assert proc.wait(20) == 0
    st = rig["st"]
    st.wait_until(lambda: not any(a.get("name") == "clp_klipper" for a in st.get("/server/extensions/list")["agents"]),
                  timeout=10, what="Moonraker to drop the agent")
    assert st.macro_vars("_CLP_STATE")["controller"] is False      # said goodbye: no more holds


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
