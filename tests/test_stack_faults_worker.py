"""The image worker (the component's child process) failing mid-layer, on the real stack
(real Klippy + real Moonraker + the [clp_klipper] component, `camera: sim`).

Fault injection (the one thing added to the real stack): the environment variable
CLP_WORKER_FAULTS, which Moonraker passes on to the image worker it starts; the
worker obeys it during the named layer's detection (child.py). The faults: detection
raising (the controller's own step failure), `os.abort()`, SIGKILL, a hang (detection
and the worker's loop blocked), a memory hog (about 1 GB/s) under worker_memory_mb.
Each costs its one layer: "not judged" with the reason, the hold released by the
component (never the watchdog), Moonraker up throughout, the next layer inspected by a
new worker that took the print up again from its report folder, and the print completes.
"""
from __future__ import annotations

import json

import pytest

from stack import Stack, first_layers

pytestmark = pytest.mark.stack

LAYERS = 7
PLAN = {2: "detect_crash", 3: "abort", 4: "kill", 5: "hang", 6: "memory"}
REASON = {3: "aborted (SIGABRT)", 4: "was killed (SIGKILL)", 5: "(hung)", 6: "went over its memory limit"}
WATCHDOG = 20
MEMORY_MB = 400


def test_worker_faults_cost_one_layer_each(tmp_path, bundled_bellow, monkeypatch):
    monkeypatch.setenv("CLP_WORKER_FAULTS", ",".join(f"{k}={v}" for k, v in PLAN.items()))
    src = first_layers(bundled_bellow(0.3), tmp_path / "bellow_worker.gcode", LAYERS)
    opts = {"camera": "sim", "sim_preset": "good", "sim_seed": 1, "worker_memory_mb": MEMORY_MB}
    with Stack(tmp_path, clp_options=opts, extra_printer_cfg=f"[clp_hold]\nwatchdog_timeout: {WATCHDOG}\n") as st:
        moonraker_pid = st.moonraker.pid
        st.upload(src)
        st.post("/printer/print/start", filename=src.name)
        assert st.wait_print_state("complete", timeout=240) == "complete"
        st.wait_until(lambda: (st.get("/server/clp/status")["print"] or {}).get("active") is False, timeout=60,
                      what="the report")
        assert st.moonraker.poll() is None and st.moonraker.pid == moonraker_pid, "Moonraker stayed up"
        assert st.get("/server/info")["klippy_state"] == "ready"
        # after a whole print (index, detection, report page, annotated image): Moonraker's own
        # process has mapped neither numpy nor OpenCV
        n = next(l["index"] for l in st.get("/server/clp/report")["report"]["layers"] if l["frames"])
        status_code, ctype, jpeg = st.request("GET", "/server/clp/image", params={"layer": n, "kind": "annotated"}, raw=True)
        assert status_code == 200 and ctype.startswith("image/jpeg") and jpeg[:2] == b"\xff\xd8"
        maps = open(f"/proc/{moonraker_pid}/maps").read()
        assert "numpy" not in maps and "cv2" not in maps, "numpy/OpenCV mapped in Moonraker's process"
        h = st.hold()
        assert h["held"] == LAYERS and h["last_outcome"] == "released"
        assert h["watchdog"] == 0, "the component, not the watchdog, ended every hold"
        status = st.get("/server/clp/status")
        rep = st.get("/server/clp/report")["report"]
        log = (st.data / "logs" / "moonraker.log").read_text(errors="replace")
        meta = json.load(open(st.data / "clp" / "reports" / status["print"]["report"] / "moonraker.json"))

    assert all(f"injected fault {m} at layer {n}" in log for n, m in PLAN.items()), "a fault was not injected"
    entries = {e["layer"]: e for e in meta["layers"]}
    print("\nhold per layer (s): " + ", ".join(f"{n}:{PLAN.get(n, 'ok')}={entries[n]['hold_s']:.2f}" for n in sorted(entries)))
    print("worker:", status["worker"])
    # one record per layer, each fault's in the report the next worker continued
    assert sorted(l["index"] for l in rep["layers"]) == list(range(1, LAYERS + 1))
    layers = {l["index"]: l for l in rep["layers"]}
    for n in (1, LAYERS):
        assert layers[n]["judged"] and not layers[n]["error"], layers[n]
    assert "injected detection crash" in (layers[2]["error"] or "")
    for n, why in REASON.items():
        assert "image worker" in (layers[n]["error"] or "") and why in layers[n]["error"], (n, layers[n])
        e = entries[n]
        assert why in e.get("error", "") and not e.get("judged"), e
        assert e["outcome"] == "released" and e["hold_s"] < WATCHDOG, e
    assert entries[2]["outcome"] == "released" and not entries[2]["judged"]
    # a new worker per fault; each took the print up from its report folder
    assert status["worker"]["starts"] >= 1 + len(REASON), status["worker"]
    assert sum("new image worker" in str(m.get("why")) for m in rep.get("rejoined") or []) >= len(REASON), rep.get("rejoined")
    assert status["worker"]["peak_rss_mb"] >= MEMORY_MB


def test_faults_said_on_the_console(tmp_path, bundled_bellow, monkeypatch):
    """A lost worker's layer has its one console line, with the reason (the user sees why)."""
    monkeypatch.setenv("CLP_WORKER_FAULTS", "2=kill")
    src = first_layers(bundled_bellow(0.3), tmp_path / "bellow_kill.gcode", 3)
    opts = {"camera": "sim", "sim_preset": "good", "sim_seed": 1}
    with Stack(tmp_path, clp_options=opts) as st:
        st.upload(src)
        st.post("/printer/print/start", filename=src.name)
        assert st.wait_print_state("complete", timeout=120) == "complete"
        lines = [m["message"] for m in st.gcode_store() if "layer 2:" in m["message"]]
        assert any("not judged (image worker was killed (SIGKILL)" in l for l in lines), lines
        assert st.hold()["watchdog"] == 0
