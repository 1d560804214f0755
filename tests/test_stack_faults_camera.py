"""Camera faults and preflight on the real stack (real Klippy + real Moonraker +
the [clp_klipper] component), with a real HTTP snapshot camera: a small server in
this test that answers each request the way the test plans for the layer being
held (it reads `printer.clp_hold.layer` from Moonraker). Stand-in: the frames
themselves (noise of the calibration's size; there is no camera lens here).

* a layer whose capture fails (HTTP 404, a black frame, no answer within the
  capture timeout, the connection closed with nothing) is "not judged", its hold
  released by the component (not the [clp_hold] extra's watchdog), and the print completes;
* preflight at print start: OK with a good camera; the camera answering black, a
  missing [gcode_arcs] for a file with arcs, a missing calibration file each turn
  inspection off for that print with a console line and /server/clp/status saying
  which check failed; its layers are not held (the component declines them) and are
  in the report as not inspected — and the print completes.
"""
from __future__ import annotations

import http.server
import json
import os
import socket
import threading
import time

import numpy as np
import pytest

from stack import Stack, first_layers, free_port

pytestmark = pytest.mark.stack

LAYERS = 6


class PlannedCamera:
    """An HTTP snapshot camera whose answer depends on the layer being held."""

    def __init__(self, st: Stack, size: tuple[int, int], port: int):
        import cv2
        rng = np.random.default_rng(7)
        w, h = size
        img = rng.integers(60, 200, (h, w, 3), dtype=np.uint8)
        self.ok = cv2.imencode(".jpg", img)[1].tobytes()
        self.black = cv2.imencode(".jpg", np.zeros((h, w, 3), np.uint8))[1].tobytes()
        self.plan: dict = {}            # layer -> mode; "*" for every other layer
        self.asked: list[tuple[int, str]] = []
        self.st = st
        cam = self

        class H(http.server.BaseHTTPRequestHandler):
            def log_message(self, *a):
                pass

            def do_GET(self):
                layer = int(cam.st.hold()["layer"])       # the layer being held (else the last one)
                mode = cam.plan.get(layer, cam.plan.get("*", "ok"))
                cam.asked.append((layer, mode))
                if mode == "404":
                    self.send_error(404, "no such snapshot")
                    return
                if mode == "hang":
                    time.sleep(7.0)          # past the capture timeout (5 s)
                if mode == "close":
                    self.connection.shutdown(socket.SHUT_RDWR)
                    return
                body = cam.black if mode == "black" else cam.ok
                try:
                    self.send_response(200)
                    self.send_header("Content-Type", "image/jpeg")
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                except (BrokenPipeError, ConnectionResetError):
                    pass                     # the camera client gave up waiting (the "hang" layer)

        self.port = port
        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", self.port), H)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture(scope="module")
def rig(tmp_path_factory, bundled_bellow, corpus):
    from clp_klipper.gcode.index import index_file
    from clp_klipper.hosts.sim import sim_camera_model

    tmp = tmp_path_factory.mktemp("stack-faults-camera")
    src = first_layers(bundled_bellow(0.3), tmp / "bellow_cam.gcode", LAYERS)
    arcs = first_layers(corpus("prusaslicer274_screw_arcs.gcode"), tmp / "screw_arcs.gcode", 3)
    cal = sim_camera_model(index_file(src))
    cal_path = tmp / "printer_data" / "config" / "clp_camera.yaml"
    cal_path.parent.mkdir(parents=True, exist_ok=True)
    cal.save(str(cal_path))
    cam_port = free_port()
    opts = {"camera": f"http://127.0.0.1:{cam_port}/snapshot.jpg", "calibration": str(cal_path),
            "shadow": "True"}
    with Stack(tmp, clp_options=opts, extra_printer_cfg="[clp_hold]\nwatchdog_timeout: 30\n") as st:
        cam = PlannedCamera(st, tuple(cal.image_size), cam_port)
        st.upload(src)
        st.upload(arcs)
        yield {"st": st, "cam": cam, "src": src, "arcs": arcs, "cal": cal_path}
        cam.close()


def _newest_job(st: Stack) -> dict:
    jobs = st.get("/server/history/list", limit=1)["jobs"]
    return jobs[0] if jobs else {}


def print_done(st: Stack, name: str, timeout: float = 150) -> dict:
    """Start `name`, wait for its history entry to end and for the component to close its
    session (print_stats alone still says the last print's "complete" right after the start)."""
    before = _newest_job(st).get("job_id")
    st.post("/printer/print/start", filename=name)
    job = st.wait_until(lambda: (lambda j: j if j.get("job_id") != before and j.get("status") != "in_progress" else None)(
        _newest_job(st)), timeout=timeout, every=0.25, what=f"the print of {name} to end")
    st.wait_until(lambda: (lambda p: p and p.get("job_id") == job["job_id"] and not p.get("active"))(
        st.get("/server/clp/status")["print"]), timeout=30, what="the component to close the print")
    return job


COUNTS = ("held", "watchdog", "skipped", "declined", "no_controller")


def _print(st: Stack, name: str) -> dict:
    before = st.hold()
    job = print_done(st, name)
    assert job["status"] == "completed", job
    after = st.hold()
    return {"status": st.get("/server/clp/status"), "report": st.get("/server/clp/report")["report"],
            "delta": {k: after[k] - before[k] for k in COUNTS},
            "console": [m["message"] for m in st.gcode_store()]}


def test_capture_failures_are_not_judged_and_released(rig):
    st, cam = rig["st"], rig["cam"]
    cam.plan = {3: "404", 4: "black", 5: "hang", 6: "close"}
    out = _print(st, rig["src"].name)
    pre = out["status"]["print"]["preflight"]
    assert pre["ok"], pre["checks"]
    assert out["delta"] == {"held": LAYERS, "watchdog": 0, "skipped": 0, "declined": 0, "no_controller": 0}
    layers = {l["index"]: l for l in out["report"]["layers"]}
    assert sorted(layers) == list(range(1, LAYERS + 1))
    # the camera's "ok" frame is noise with nothing printed in view: the outline finds no edges
    # to register to, so those layers are not judged (never a count from a frame of nothing)
    for n in (1, 2):
        assert not layers[n]["judged"] and "outline not registered" in (layers[n]["error"] or ""), layers[n]
    for n in (3, 4, 5, 6):
        assert not layers[n]["judged"] and layers[n]["error"], layers[n]
    assert "404" in layers[3]["error"]
    assert "black frame" in layers[4]["error"]
    assert "no snapshot within 5.0 s" in layers[5]["error"]
    lines = [m for m in out["console"] if m.startswith("clp: layer ")]
    assert [l for l in lines if "not judged" in l] and len([l for l in lines if "not judged" in l]) >= 4
    meta = json.load(open(os.path.join(st.data, "clp", "reports", out["status"]["print"]["report"], "moonraker.json")))
    assert [(e["layer"], e["outcome"]) for e in meta["layers"]] == [(n, "released") for n in range(1, LAYERS + 1)]


def test_preflight_camera_black_turns_inspection_off(rig):
    st, cam = rig["st"], rig["cam"]
    cam.plan = {"*": "black"}       # the probe may come while layer 1 is already held
    out = _print(st, rig["src"].name)
    pre = out["status"]["print"]["preflight"]
    assert not pre["ok"] and pre["failed"] == ["camera"]
    assert any("preflight: the camera answers but black frame" in m for m in out["console"])
    assert any("inspection is off for this print" in m for m in out["console"])
    layers = out["report"]["layers"]
    assert [l["index"] for l in layers] == list(range(1, LAYERS + 1))
    assert all(not l["judged"] and l["skipped"].startswith("preflight failed (camera)") for l in layers), layers
    # Not held once preflight has failed (the component declines: nothing moves); only a
    # layer that ends before the preflight is done is held, and released uninspected.
    d = out["delta"]
    assert d["watchdog"] == 0 and d["held"] <= 1 and d["held"] + d["declined"] == LAYERS, d
    meta = json.load(open(os.path.join(st.data, "clp", "reports", out["status"]["print"]["report"], "moonraker.json")))
    assert all(e["outcome"] == "not inspected" for e in meta["layers"][d["held"]:]), meta["layers"]


def test_preflight_arcs_without_gcode_arcs(rig):
    st, cam = rig["st"], rig["cam"]
    cam.plan = {}
    out = _print(st, rig["arcs"].name)
    pre = out["status"]["print"]["preflight"]
    assert "gcode_arcs" in pre["failed"], pre
    msg = next(c["message"] for c in pre["checks"] if c["name"] == "gcode_arcs")
    assert "[gcode_arcs] missing" in msg and "G2/G3" in msg
    assert any("[gcode_arcs] missing" in m for m in out["console"])
    layers = out["report"]["layers"]
    assert [l["index"] for l in layers] == [1, 2, 3]
    assert all(not l["judged"] and l["skipped"].startswith("preflight failed") for l in layers), layers
    assert out["delta"]["held"] <= 1 and out["delta"]["watchdog"] == 0


def test_preflight_calibration_missing(rig):
    st, cam = rig["st"], rig["cam"]
    cal = rig["cal"]
    os.rename(cal, str(cal) + ".away")
    try:
        before = st.hold()
        assert print_done(st, rig["src"].name)["status"] == "completed"
        status = st.get("/server/clp/status")
        pre = status["print"]["preflight"]
        assert pre["failed"] == ["calibration"] and "clp calibrate" in pre["checks"][-1]["message"]
        assert any("calibration" in m and "not found" in m for m in (x["message"] for x in st.gcode_store()))
        after = st.hold()
        d = {k: after[k] - before[k] for k in COUNTS}
        # no controller for this print: declined, nothing moves (only a layer that ends before
        # the session has opened is held, and released at once)
        assert d["watchdog"] == 0 and d["held"] <= 1 and d["held"] + d["declined"] == LAYERS, d
    finally:
        os.rename(str(cal) + ".away", cal)
