"""clp-klipper beside the real moonraker-timelapse on the real stack: real Klippy with
the [clp_hold] extra, real Moonraker with the [clp_klipper] component and timelapse's
own component (timelapse.py linked into Moonraker's components folder, `[timelapse]`
in moonraker.conf, its timelapse.cfg included in printer.cfg, as its install does),
the real Mainsail client.cfg. The webcam timelapse fetches with wget is a small HTTP
server of this test serving a JPEG (there is no camera here); `camera: sim` for clp.

* per-layer mode with parking: the slicer's before-layer-change G-code runs
  TIMELAPSE_TAKE_FRAME (it pauses with the base PAUSE, parks, waits for its frame):
  at each layer boundary clp's hold (CAPTURE_LAYER n, then WIPE_Z n) comes first, the
  frame after it; every frame is taken, every layer inspected;
* hyperlapse mode: timelapse's timer fires TIMELAPSE_TAKE_FRAME every cycle; a frame
  that falls in a clp hold waits for it (the hold keeps the G-code queue) instead of
  cutting into it: every frame is taken and every layer inspected.
"""
from __future__ import annotations

import subprocess
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np
import pytest

from stack import REAL_CONFIGS, Stack, first_layers, moonraker_python, need_real_configs

pytestmark = pytest.mark.stack

LAYERS = 4
TIMELAPSE = REAL_CONFIGS / "moonraker-timelapse"


class Snapshots:
    """A webcam's snapshot URL (what timelapse's wget fetches per frame)."""

    def __init__(self):
        ok, jpg = cv2.imencode(".jpg", np.full((48, 64, 3), 90, np.uint8))
        body = jpg.tobytes()
        self.requests = 0
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802 - http.server's name
                outer.requests += 1
                self.send_response(200)
                self.send_header("Content-Type", "image/jpeg")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *a):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/snapshot.jpg"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self):
        self.server.shutdown()


class TimelapseStack(Stack):
    def __init__(self, tmp: Path, timelapse: dict, **kw):
        self.timelapse = timelapse
        super().__init__(tmp, **kw)

    def __enter__(self):
        comps = subprocess.run([str(moonraker_python(self.root)), "-c", "import moonraker.components as c; print(c.__path__[0])"],
                               capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
        link = Path(comps) / "timelapse.py"
        if not (link.is_symlink() and link.resolve() == (TIMELAPSE / "timelapse.py").resolve()):
            if link.exists() or link.is_symlink():
                link.unlink()
            link.symlink_to(TIMELAPSE / "timelapse.py")
        return super().__enter__()

    def _write_configs(self) -> None:
        super()._write_configs()
        cfg = self.data / "config"
        (cfg / "timelapse.cfg").write_bytes((TIMELAPSE / "timelapse.cfg").read_bytes())
        printer = cfg / "printer.cfg"
        printer.write_text(printer.read_text() + "\n[include timelapse.cfg]\n")
        conf = cfg / "moonraker.conf"
        opts = "".join(f"{k}: {v}\n" for k, v in self.timelapse.items())
        conf.write_text(conf.read_text() + f"\n[timelapse]\noutput_path: {self.data / 'timelapse'}/\n"
                        f"frame_path: {self.data / 'frames'}/\n" + opts)


def with_frames(path: Path) -> Path:
    """TIMELAPSE_TAKE_FRAME after each ;LAYER_CHANGE ;Z ;HEIGHT block (PrusaSlicer's
    before-layer-change G-code position), as a user of moonraker-timelapse has it."""
    out, pending = [], False
    for line in path.read_text().splitlines(keepends=True):
        out.append(line)
        if line.startswith(";LAYER_CHANGE"):
            pending = True
        elif pending and line.startswith(";HEIGHT"):
            out.append("TIMELAPSE_TAKE_FRAME\n")
            pending = False
    path.write_text("".join(out))
    return path


def _frames(st: Stack) -> list[Path]:
    return sorted((st.data / "frames").glob("frame*.jpg"))


@pytest.fixture()
def snapshots():
    need_real_configs()
    s = Snapshots()
    yield s
    s.close()


def test_per_layer_frames_with_parking(tmp_path, bundled_bellow, snapshots):
    src = with_frames(first_layers(bundled_bellow(0.3), tmp_path / "bellow_timelapse.gcode", LAYERS))
    opts = {"camera": "sim", "sim_preset": "poor", "sim_seed": 3}
    tl = {"snapshoturl": snapshots.url, "mode": "layermacro", "parkhead": "True", "parkpos": "back_right",
          "autorender": "False", "park_time": "0.1"}
    with TimelapseStack(tmp_path, tl, clp_options=opts) as st:
        st.upload(src)
        stored = (st.data / "gcodes" / src.name).read_text()
        assert stored.count("\nCAPTURE_LAYER LAYER=") == LAYERS and stored.count("\nTIMELAPSE_TAKE_FRAME\n") == LAYERS
        # in the file: clp's hold of layer n comes before the frame at the change to layer n+1
        assert stored.index("CAPTURE_LAYER LAYER=1 ") < stored.index("TIMELAPSE_TAKE_FRAME", stored.index(";Z:0.6"))
        st.post("/printer/print/start", filename=src.name)
        assert st.wait_print_state("complete", timeout=150) == "complete"
        st.wait_until(lambda: len(_frames(st)) >= LAYERS, timeout=20, what="the frames")
        assert len(_frames(st)) == LAYERS and snapshots.requests == LAYERS
        assert st.macro_vars("TIMELAPSE_TAKE_FRAME")["takingframe"] is False
        h = st.hold()
        assert h["held"] == LAYERS and h["watchdog"] == 0 and h["ended_early"] == 0
        st.wait_until(lambda: (st.get("/server/clp/status")["print"] or {}).get("active") is False, timeout=30,
                      what="the report")
        rep = st.get("/server/clp/report")["report"]
        assert [l["index"] for l in rep["layers"]] == list(range(1, LAYERS + 1))
        assert all(l["judged"] for l in rep["layers"]), rep["layers"]
        assert st.user_runs() == {"pause": 0, "resume": 0}   # timelapse uses the base PAUSE, clp none


def test_hyperlapse_frames_wait_for_the_hold(tmp_path, bundled_bellow, snapshots):
    src = first_layers(bundled_bellow(0.3), tmp_path / "bellow_hyperlapse.gcode", LAYERS)
    # each clp capture takes 2 s of wall-clock time (as a camera does): timed frames fall in holds
    opts = {"camera": "sim", "sim_preset": "good", "sim_seed": 1, "sim_latency": 2.0}
    tl = {"snapshoturl": snapshots.url, "mode": "hyperlapse", "hyperlapse_cycle": "2", "parkhead": "False",
          "autorender": "False"}
    with TimelapseStack(tmp_path, tl, clp_options=opts) as st:
        st.upload(src)
        notes = st.listen("notify_timelapse_event")
        st.post("/printer/print/start", filename=src.name)
        assert st.wait_print_state("complete", timeout=150) == "complete"
        notes.close()
        h = st.hold()
        assert h["held"] == LAYERS and h["watchdog"] == 0 and h["ended_early"] == 0
        frames = [p[0] for p in notes.items if p and p[0].get("action") == "newframe"]
        assert len(frames) >= 2, "the print lasted several hyperlapse cycles"
        assert all(f.get("status") == "success" for f in frames), frames
        assert snapshots.requests == len(frames)
        st.wait_until(lambda: (st.get("/server/clp/status")["print"] or {}).get("active") is False, timeout=30,
                      what="the report")
        rep = st.get("/server/clp/report")["report"]
        assert [l["index"] for l in rep["layers"]] == list(range(1, LAYERS + 1))
        assert all(l["judged"] for l in rep["layers"]), rep["layers"]
