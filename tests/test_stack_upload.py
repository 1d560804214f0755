"""Prepare on upload through real Moonraker (the [clp_klipper] component hooks
Moonraker 0.11's upload path): prepared before Moonraker reads the metadata,
atomically and off Moonraker's loop; a file with hooks is left alone; a file
that cannot be prepared is stored unchanged and the console says why; an
upload with print=true starts the prepared file. Also: a bad [clp_klipper]
option stops the component from loading with a message naming the option."""
from __future__ import annotations

import hashlib
import threading
import time

import pytest

from stack import Stack, first_layers

pytestmark = pytest.mark.stack


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("stack-upload")
    with Stack(tmp, clp_options={"camera": "sim", "sim_preset": "good", "report_retention": 2}) as st:
        yield st


def test_already_prepared_file_left_alone(stack, bundled_bellow, tmp_path):
    st = stack
    src = first_layers(bundled_bellow(0.3), tmp_path / "twice.gcode", 3)
    st.upload(src)
    once = (st.data / "gcodes" / "twice.gcode").read_bytes()
    again = tmp_path / "twice_again.gcode"
    again.write_bytes(once)
    st.upload(again)
    stored = (st.data / "gcodes" / "twice_again.gcode").read_bytes()
    assert hashlib.sha256(stored).hexdigest() == hashlib.sha256(once).hexdigest()
    assert st.get("/server/clp/status")["prepared_uploads"][-1]["result"].startswith("already prepared")


def test_unpreparable_file_stored_unchanged_and_said(stack, tmp_path):
    st = stack
    bad = tmp_path / "notes.gcode"
    bad.write_bytes(b"; just a comment, no moves\nM117 hello\n")
    st.upload(bad)
    assert (st.data / "gcodes" / "notes.gcode").read_bytes() == bad.read_bytes()
    entry = st.get("/server/clp/status")["prepared_uploads"][-1]
    assert entry["result"] == "not prepared" and entry["error"]
    msgs = [m["message"] for m in st.gcode_store(50)]
    assert any("notes.gcode was stored without the layer hooks" in m for m in msgs)


def test_non_gcode_upload_untouched(stack, tmp_path):
    st = stack
    cfg = tmp_path / "extra.cfg"
    cfg.write_text("[gcode_macro HELLO]\ngcode:\n  M117 hi\n")
    st.upload(cfg)  # gcodes root, but not a G-code extension
    assert (st.data / "gcodes" / "extra.cfg").read_text() == cfg.read_text()


def test_upload_and_print_starts_prepared_file(stack, bundled_bellow, tmp_path):
    st = stack
    src = first_layers(bundled_bellow(0.3), tmp_path / "go.gcode", 3)
    before = st.hold()["held"]        # layers the [clp_hold] extra held
    res = st.upload(src, start_print=True)
    assert res["print_started"] is True
    assert st.wait_print_state("complete", timeout=120) == "complete"
    assert st.hold()["held"] - before == 3


def test_reports_pruned_to_retention_and_linked(stack, bundled_bellow, tmp_path):
    st = stack
    src = first_layers(bundled_bellow(0.3), tmp_path / "keep.gcode", 2)
    st.upload(src)
    for _ in range(3):
        st.post("/printer/print/start", filename=src.name)
        assert st.wait_print_state("complete", timeout=60) == "complete"
        st.wait_until(lambda: not st.get("/server/clp/status")["print"]["active"], timeout=20, what="report")
    root = st.data / "clp" / "reports"
    dirs = sorted(p.name for p in root.iterdir() if p.is_dir())
    assert len(dirs) == 2
    jobs = st.get("/server/history/list", limit=3)["jobs"]
    newest = st.get("/server/clp/report", job_id=jobs[0]["job_id"])
    assert newest["report_dir"].endswith(dirs[-1])
    code, _ = st.http_error("GET", "/server/clp/report", params={"job_id": jobs[2]["job_id"]})
    assert code == 404                                  # pruned with its folder


def test_unprepared_file_printed_is_said_once(stack, bundled_bellow):
    """A file that bypassed the upload (copied into the gcodes folder) prints without
    inspection, and the console says so at the start."""
    st = stack
    path = first_layers(bundled_bellow(0.3), st.data / "gcodes" / "copied.gcode", 2)
    # a filament-change style PAUSE in the file: file-output mode prints too fast for a
    # status update to see it running otherwise
    path.write_text(path.read_text().replace(";LAYER_CHANGE", "PAUSE\n;LAYER_CHANGE", 2).replace("PAUSE\n;LAYER_CHANGE", ";LAYER_CHANGE", 1))
    before = st.hold()["holds"]       # the extra's CLP_HOLD never ran: no hook in the file
    st.post("/printer/print/start", filename="copied.gcode")
    assert st.wait_print_state("paused", timeout=60) == "paused"
    st.wait_until(lambda: any("copied.gcode has no CAPTURE_LAYER hooks" in m["message"] for m in st.gcode_store(100)),
                  timeout=20, what="the console line")
    st.post("/printer/print/resume")
    assert st.wait_print_state("complete", timeout=60) == "complete"
    assert st.hold()["holds"] == before
    msgs = [m["message"] for m in st.gcode_store(300) if m["type"] == "response"]
    assert sum("copied.gcode has no CAPTURE_LAYER hooks" in m for m in msgs) == 1


def test_component_lives_in_moonrakers_environment(stack):
    """Installed the way a user's host has it: Moonraker's pyserial pin (3.4) and
    the package's dependencies side by side in Moonraker's own environment."""
    import subprocess
    from stack import moonraker_python
    out = subprocess.run([str(moonraker_python(st_root := stack.root)), "-c",
                          "import serial, numpy, cv2, yaml, clp_klipper.hosts.moonraker.component as c, "
                          "moonraker.components.clp_klipper as shim; print(serial.VERSION, shim.load_component is c.load_component)"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["3.4", "True"], (st_root, out.stdout)


def test_moonraker_serves_while_a_large_file_is_prepared(stack, bundled_bellow):
    """The whole 0.1 mm bellows (the largest bundled file) is prepared in Moonraker's
    thread pool: other requests are answered meanwhile. (Times are measured in
    tests/stack_bench.py, not asserted: here it must answer at all, during the upload.)"""
    st = stack
    src = bundled_bellow(0.1)
    answered: list[float] = []
    done = threading.Event()

    def poll():
        while not done.is_set():
            t = time.perf_counter()
            st.get("/server/clp/status")
            answered.append(time.perf_counter() - t)
            time.sleep(0.02)

    th = threading.Thread(target=poll, daemon=True)
    th.start()
    t0 = time.perf_counter()
    st.upload(src, name="big.gcode")
    upload_s = time.perf_counter() - t0
    done.set()
    th.join(5)
    entry = st.get("/server/clp/status")["prepared_uploads"][-1]
    assert entry["filename"] == "big.gcode" and entry["layers"] > 100
    assert len(answered) >= 3, f"status answered {len(answered)} times during a {upload_s:.1f} s upload"
    meta = st.get("/server/files/metadata", filename="big.gcode")
    assert meta["size"] == (st.data / "gcodes" / "big.gcode").stat().st_size


def test_bad_option_names_the_option(tmp_path):
    with Stack(tmp_path, clp_options={"camera": "sim", "sim_preset": "awful"}, expect_component=False) as st:
        info = st.get("/server/info")
        assert "clp_klipper" in info["failed_components"]
        assert any("sim_preset" in w for w in info["warnings"]), info["warnings"]
