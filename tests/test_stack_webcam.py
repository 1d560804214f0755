"""The `clp` webcam on the real stack: real Klippy + real Moonraker (its own webcam component
and database), the real moonraker-timelapse component, install/uninstall.sh. `camera: sim`
is the only stand-in (there is no camera here): the layers it renders are what the webcam
image shows, annotated.

* the entry is in /server/webcams/list with the mjpegstreamer-adaptive service, relative
  URLs and 1 fps, after the user's `[webcam]` section and after a webcam a user adds while
  Moonraker runs, and still last after a restart (the database's key order);
* the snapshot is the placeholder while idle, and during a print a valid JPEG that changes
  from layer to layer; it answers without authorisation;
* a user's delete is kept (also across a restart) until action=add, a user's edit is kept;
* with moonraker-timelapse and no camera of the user's, clp is not listed (timelapse
  would take it); with one, timelapse keeps the user's camera;
* uninstall.sh removes the entry.
"""
from __future__ import annotations

import subprocess
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from stack import REPO, Stack, first_layers, moonraker_python
from test_stack_coexist_timelapse import TimelapseStack

pytestmark = pytest.mark.stack

IDLE = (REPO / "clp_klipper" / "hosts" / "moonraker" / "webcam_idle.jpg").read_bytes()
USER_CAM = """
[webcam user]
service: mjpegstreamer
stream_url: /webcam/?action=stream
snapshot_url: {snapshot}
"""


class ConfStack(Stack):
    """A Stack with more moonraker.conf (a [webcam] section, ...)."""

    def __init__(self, tmp: Path, more_conf: str = "", **kw):
        self.more_conf = more_conf
        super().__init__(tmp, **kw)

    def _write_configs(self) -> None:
        super()._write_configs()
        conf = self.data / "config" / "moonraker.conf"
        conf.write_text(conf.read_text() + self.more_conf)


def cams(st: Stack) -> list[dict]:
    return st.get("/server/webcams/list")["webcams"]


def names(st: Stack) -> list[str]:
    return [c["name"] for c in cams(st)]


def snapshot(st: Stack) -> bytes:
    code, ctype, body = st.request("GET", "/server/clp/webcam/snapshot", raw=True)
    assert code == 200 and ctype.startswith("image/jpeg")
    return body


def is_jpeg(b: bytes) -> bool:
    img = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
    return img is not None and img.shape[0] > 16 and img.shape[1] > 16


def test_listed_after_the_users_cameras_and_changes_per_layer(tmp_path, bundled_bellow):
    src = first_layers(bundled_bellow(0.3), tmp_path / "bellow_cam.gcode", 3)
    opts = {"camera": "sim", "sim_preset": "poor", "sim_seed": 3}
    with ConfStack(tmp_path, USER_CAM.format(snapshot="/webcam/?action=snapshot"), clp_options=opts) as st:
        listed = cams(st)
        assert [c["name"] for c in listed] == ["user", "clp"]
        clp = listed[-1]
        assert clp["service"] == "mjpegstreamer-adaptive" and clp["target_fps"] == 1
        assert clp["snapshot_url"] == "/server/clp/webcam/snapshot" and clp["stream_url"] == "/server/clp/webcam/stream"
        assert clp["source"] == "database" and clp["icon"] == "mdiPrinter3dNozzle"   # an icon Mainsail 2.18 knows
        # a webcam a user adds while Moonraker runs goes in before clp's
        st.post("/server/webcams/item", name="door", service="mjpegstreamer", stream_url="/door/stream")
        st.wait_until(lambda: names(st) == ["user", "door", "clp"], timeout=5, what="clp moved last")
        assert snapshot(st) == IDLE
        st.upload(src)
        seen: list[bytes] = []
        stop = threading.Event()

        def poll():
            while not stop.is_set():
                b = snapshot(st)
                if not seen or b != seen[-1]:
                    seen.append(b)
                time.sleep(0.05)

        th = threading.Thread(target=poll, daemon=True)
        th.start()
        st.post("/printer/print/start", filename=src.name)
        assert st.wait_print_state("complete", timeout=90) == "complete"
        st.wait_until(lambda: snapshot(st) == IDLE, timeout=20, what="the placeholder after the print")
        stop.set()
        th.join(5)
        layers = [b for b in seen if b != IDLE]
        assert len(layers) >= 2, f"{len(layers)} layer images seen"      # changes from layer to layer
        assert len(set(layers)) == len(layers) and all(is_jpeg(b) for b in layers)
        status = st.get("/server/clp/status")["webcam"]
        assert status["status"] == "registered" and status["showing"] == "placeholder"


def test_a_users_delete_is_kept(tmp_path):
    with ConfStack(tmp_path, clp_options={"camera": "sim"}) as st:
        assert names(st) == ["clp"]
        st.request("DELETE", "/server/webcams/item", params={"name": "clp"})
        st.wait_until(lambda: st.get("/server/clp/status")["webcam"]["status"] == "deleted", timeout=5, what="deleted")
        assert "was deleted in the UI" in st.get("/server/clp/status")["webcam"]["message"]
        st.wait_until(lambda: any("was deleted in the UI" in e["message"] for e in st.gcode_store()), timeout=5,
                      what="the console line")
        st.restart_moonraker()
        assert names(st) == []                                      # not added again
        assert st.post("/server/clp/webcam", action="add")["status"] == "registered"
        assert names(st) == ["clp"]


def test_a_users_edit_is_kept_and_clp_stays_last_after_a_restart(tmp_path):
    with ConfStack(tmp_path, clp_options={"camera": "sim"}) as st:
        # a webcam a user adds while Moonraker runs: its random uid, clp's sorts after it
        st.post("/server/webcams/item", name="door", service="mjpegstreamer", stream_url="/door/stream")
        st.wait_until(lambda: names(st) == ["door", "clp"], timeout=5, what="clp moved last")
        # an edit (through the webcam API, as Mainsail's webcam settings do) is kept, also at start
        st.post("/server/webcams/item", name="clp", target_fps=2, flip_horizontal=True)
        st.wait_until(lambda: st.get("/server/clp/status")["webcam"]["status"] == "edited", timeout=5, what="edited")
        st.restart_moonraker()
        assert names(st) == ["door", "clp"]     # config first, then the database's entries in uid order
        cam = cams(st)[-1]
        assert cam["target_fps"] == 2 and cam["flip_horizontal"] is True
        assert st.get("/server/clp/status")["webcam"]["status"] == "edited"


def test_timelapse_never_takes_the_clp_webcam(tmp_path):
    with TimelapseStack(tmp_path, {"autorender": "False"}, clp_options={"camera": "sim"}) as st:
        # the only camera would be clp's, and timelapse without camera: takes the first: not listed
        assert names(st) == []
        assert st.get("/server/clp/status")["webcam"]["status"] == "waiting"
        assert "clp" not in st.get("/machine/timelapse/settings")["snapshoturl"]
        st.post("/server/webcams/item", name="mine", service="mjpegstreamer", stream_url="/webcam/?action=stream",
                snapshot_url="http://127.0.0.1:8080/?action=snapshot")
        st.wait_until(lambda: names(st) == ["mine", "clp"], timeout=5, what="clp listed after the user's camera")
        # timelapse reads the webcam list before every frame (getWebcamConfig): a settings change re-reads it
        st.post("/machine/timelapse/settings", camera="")
        assert st.get("/machine/timelapse/settings")["snapshoturl"] == "http://127.0.0.1:8080/?action=snapshot"
        # the user's camera goes away: clp's entry goes too
        st.request("DELETE", "/server/webcams/item", params={"name": "mine"})
        st.wait_until(lambda: names(st) == [], timeout=5, what="clp withdrawn")
        assert st.get("/server/clp/status")["webcam"]["status"] == "waiting"


def test_a_camera_added_and_deleted_at_once_is_no_users_delete_of_ours(tmp_path):
    """A user's camera added and deleted again before clp has finished writing its own entry:
    each webcam event starts a sync, and syncs that interleaved (one still writing the entry,
    another taking it away) left the status "registered" with no entry, which the next event
    read as the user deleting clp's webcam: it was never listed again. One change at a time,
    the entry follows the user's cameras however fast they come and go."""
    with TimelapseStack(tmp_path, {"autorender": "False"}, clp_options={"camera": "sim"}) as st:
        assert st.get("/server/clp/status")["webcam"]["status"] == "waiting"
        for i in range(6):
            st.post("/server/webcams/item", name=f"mine{i}", service="mjpegstreamer",
                    stream_url="/webcam/?action=stream", snapshot_url="http://127.0.0.1:8080/?action=snapshot")
            st.request("DELETE", "/server/webcams/item", params={"name": f"mine{i}"})
        st.wait_until(lambda: names(st) == [] and st.get("/server/clp/status")["webcam"]["status"] == "waiting",
                      timeout=5, what="clp waiting, not listed")
        time.sleep(0.5)                                   # the last events are handled
        assert st.get("/server/clp/status")["webcam"]["status"] == "waiting"
        st.post("/server/webcams/item", name="mine", service="mjpegstreamer", stream_url="/webcam/?action=stream",
                snapshot_url="http://127.0.0.1:8080/?action=snapshot")
        st.wait_until(lambda: names(st) == ["mine", "clp"], timeout=5, what="clp listed after the user's camera")


def test_uninstall_removes_the_entry(tmp_path):
    with Stack(tmp_path, clp_options={"camera": "sim"}, installer=True) as st:
        assert names(st) == ["clp"]
        py = moonraker_python(st.root)
        comps = subprocess.run([str(py), "-I", "-c", "import moonraker, os; print(os.path.dirname(moonraker.__path__[0]))"],
                               capture_output=True, text=True, check=True, cwd="/").stdout.strip()
        klipper = next((st.root / "klippy" / "lib").glob("python3*/site-packages"))

        def uninstall() -> str:
            res = subprocess.run([str(REPO / "install" / "uninstall.sh"), "--printer-data", str(st.data), "--moonraker",
                                  comps, "--moonraker-venv", str(st.root / "moonraker"), "--klipper", str(klipper),
                                  "--no-pip"], capture_output=True, text=True, timeout=120)
            assert res.returncode == 0, res.stdout + res.stderr
            return res.stdout

        assert "removed the webcam entry 'clp' from Moonraker" in uninstall()     # through the running Moonraker
        assert names(st) == []
        # Moonraker stopped: from its database file
        assert st.post("/server/clp/webcam", action="add")["status"] == "registered"
        st._stop(st.moonraker)
        db = st.data / "database" / "moonraker-sql.db"

        def rows() -> int:
            import sqlite3
            with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as conn:
                return conn.execute("SELECT COUNT(*) FROM namespace_store WHERE namespace = 'webcams'").fetchone()[0]

        assert rows() == 1
        assert "removed the clp webcam entry from Moonraker's database" in uninstall()
        assert rows() == 0


# ---- the report through Moonraker, with its authorisation on ------------------------------
class AuthStack(ConfStack):
    """Only 127.0.0.1 is trusted (the harness); requests from 127.0.0.2 need Moonraker's authorisation."""

    def _write_configs(self) -> None:
        super()._write_configs()
        conf = self.data / "config" / "moonraker.conf"
        conf.write_text(conf.read_text().replace("trusted_clients:\n  127.0.0.0/8", "trusted_clients:\n  127.0.0.1/32"))


def untrusted(st: Stack, path: str, headers: dict | None = None) -> tuple[int, str, bytes]:
    import http.client
    conn = http.client.HTTPConnection("127.0.0.1", st.port, timeout=20, source_address=("127.0.0.2", 0))
    try:
        conn.request("GET", path, headers=headers or {})
        r = conn.getresponse()
        return r.status, r.getheader("Content-Type", ""), r.read()
    finally:
        conn.close()


def test_report_behind_authorisation_with_a_oneshot_token(tmp_path, bundled_bellow):
    import json
    import re
    src = first_layers(bundled_bellow(0.3), tmp_path / "bellow_rep.gcode", 2)
    with AuthStack(tmp_path, clp_options={"camera": "sim", "sim_preset": "poor", "sim_seed": 3}) as st:
        st.upload(src)
        st.post("/printer/print/start", filename=src.name)
        assert st.wait_print_state("complete", timeout=60) == "complete"
        p = st.wait_until(lambda: (lambda p: p if p and not p["active"] else None)(st.get("/server/clp/status")["print"]),
                          timeout=30, what="the report")
        job = st.get("/server/history/list", limit=1)["jobs"][0]["job_id"]
        status = st.get("/server/clp/status")
        assert p["report_url"] == f"/server/clp/report.html?job_id={job}"
        flat = json.dumps(status)
        assert str(st.data) not in flat and "report_dir" not in flat          # no server paths
        page = p["report_url"]
        assert untrusted(st, page)[0] == 401
        key = st.get("/access/api_key")
        code, ctype, body = untrusted(st, page, {"X-Api-Key": key})
        assert code == 200 and ctype.startswith("text/html")
        view = re.search(r"url=(report/[A-Za-z0-9_-]+/report\.html)", body.decode()).group(1)
        # a link opened in a new tab: a one-shot token in the URL, good once
        tok = json.loads(untrusted(st, "/access/oneshot_token", {"X-Api-Key": key})[2])["result"]
        assert untrusted(st, f"{page}&token={tok}")[0] == 200
        assert untrusted(st, f"{page}&token={tok}")[0] == 401
        # the page and its relative links, loaded as the browser resolves them (no token)
        base = "/server/clp/" + view.rsplit("/", 1)[0] + "/"
        code, ctype, html = untrusted(st, base + "report.html")
        assert code == 200 and ctype.startswith("text/html") and b"<html" in html.lower()
        links = sorted(set(re.findall(r'(?:src|href)="([^"#:]+\.jpg)"', html.decode())))
        assert links, "the report page links no frames"
        for ln in links:
            code, ctype, img = untrusted(st, base + ln)
            assert code == 200 and ctype == "image/jpeg" and is_jpeg(img), ln
        assert untrusted(st, base + "..%2Fmoonraker.json")[0] == 404      # nothing outside the report's folder
        assert untrusted(st, "/server/clp/report/AAAAAAAAAAAAAAAAAAAA/report.html")[0] == 404
        code, _, body = untrusted(st, "/server/clp/report.html?job_id=FFFFFF", {"X-Api-Key": key})
        assert code == 404 and b"no clp report for job FFFFFF" in body
        # the console line at the end of the print links the page
        line = next(e["message"] for e in st.gcode_store() if "the report of" in e["message"])
        href = re.search(r"href='(/server/clp/report/[^']+)'", line).group(1)
        assert untrusted(st, href)[0] == 200
        # the webcam snapshot needs no authorisation (an <img> sends none)
        code, ctype, _ = untrusted(st, "/server/clp/webcam/snapshot")
        assert code == 200 and ctype.startswith("image/jpeg")


def test_webcam_require_auth_and_webcam_off(tmp_path):
    with AuthStack(tmp_path, clp_options={"camera": "sim", "webcam_require_auth": "True", "webcam": "False"}) as st:
        assert names(st) == [] and st.get("/server/clp/status")["webcam"]["status"] == "off"
        assert untrusted(st, "/server/clp/webcam/snapshot")[0] == 401
        assert untrusted(st, "/server/clp/webcam/snapshot", {"X-Api-Key": st.get("/access/api_key")})[0] == 200
