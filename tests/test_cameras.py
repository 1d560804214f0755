"""Camera sources without hardware: real HTTP servers on loopback, real OpenCV on recorded
video, real image files. No physical camera exists here; the device-path logic is tested
on its own."""
from __future__ import annotations

import asyncio
import time

import cv2
import numpy as np
import pytest
from aiohttp import web

from clp_klipper.cameras import CameraSettings, open_camera, parse_source
from clp_klipper.cameras.http import SnapshotCamera
from clp_klipper.cameras.light import LitCamera
from clp_klipper.cameras.v4l2 import V4L2Camera, resolve_device
from clp_klipper.cameras.webcam import MoonrakerWebcam
from clp_klipper.errors import CameraError


def frame(value: int, w: int = 320, h: int = 240) -> np.ndarray:
    img = np.full((h, w, 3), value, np.uint8)
    cv2.putText(img, str(value), (20, 120), cv2.FONT_HERSHEY_SIMPLEX, 3, (255 - value,) * 3, 5)
    return img


def jpeg(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize("spec,kind,target", [
    ("v4l2:/dev/video0", "v4l2", "/dev/video0"),
    ("/dev/video2", "v4l2", "/dev/video2"),
    ("http://127.0.0.1/webcam/?action=snapshot", "http", "http://127.0.0.1/webcam/?action=snapshot"),
    ("webcam:head", "webcam", "head"),
    ("files:/tmp/x/*.png", "files", "/tmp/x/*.png"),
    ("sim", "sim", ""),
    ("none", "none", ""),
])
def test_parse_source(spec, kind, target):
    src = parse_source(spec)
    assert (src.kind, src.target) == (kind, target)


@pytest.mark.parametrize("spec", ["", "rtsp://cam/live", "usb:3", "webcam:"])
def test_unknown_sources_are_refused_with_the_choices(spec):
    with pytest.raises(CameraError, match="v4l2:/dev/videoN"):
        parse_source(spec)


def test_sim_needs_a_simulated_print():
    with pytest.raises(CameraError, match="simulated"):
        open_camera("sim")
    assert open_camera("none") is None


def test_files_source_in_order_and_exhaustion(tmp_path):
    for i, v in enumerate((40, 120, 200)):
        cv2.imwrite(str(tmp_path / f"L{i:03d}.png"), frame(v))
    cam = open_camera(f"files:{tmp_path}/L*.png")

    async def run():
        got = [int(np.median(await cam.capture(time.monotonic()))) for _ in range(3)]
        with pytest.raises(CameraError, match="all 3 frames used"):
            await cam.capture(time.monotonic())
        return got

    got = asyncio.run(run())
    assert got[0] < got[1] < got[2]
    with pytest.raises(CameraError, match="matches no file"):
        open_camera(f"files:{tmp_path}/nothing*.png")


def test_v4l2_device_path_logic():
    with pytest.raises(CameraError, match="does not exist"):
        resolve_device("/dev/video97")
    with pytest.raises(CameraError, match="does not exist"):
        resolve_device("98")  # a bare index means /dev/video98
    with pytest.raises(CameraError, match="neither a video device nor a file"):
        resolve_device("/no/such/thing")


def test_v4l2_source_reads_a_recorded_video_through_opencv(tmp_path):
    path = str(tmp_path / "rec.avi")
    out = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 5, (320, 240))
    assert out.isOpened()
    for v in (30, 90, 150, 210):
        out.write(frame(v))
    out.release()
    cam = V4L2Camera(path, CameraSettings(exposure=100, focus=0, white_balance=4000))

    async def run():
        vals = [float(np.median(await cam.capture(time.monotonic()))) for _ in range(4)]
        with pytest.raises(CameraError, match="no more frames"):
            await cam.capture(time.monotonic())
        await cam.close()
        return vals

    vals = asyncio.run(run())
    assert vals == sorted(vals) and vals[-1] - vals[0] > 100


class Server:
    """A local aiohttp server: snapshot, stream, stale-then-fresh, slow and the webcam list."""

    def __init__(self):
        self.hits = 0
        self.app = web.Application()
        self.app.router.add_get("/snapshot", self.snapshot)
        self.app.router.add_get("/stale", self.stale)
        self.app.router.add_get("/stream", self.stream)
        self.app.router.add_get("/slow", self.slow)
        self.app.router.add_get("/empty", self.empty)
        self.app.router.add_get("/server/webcams/list", self.webcams)

    async def snapshot(self, request):
        self.hits += 1
        return web.Response(body=jpeg(frame(128)), content_type="image/jpeg")

    async def stale(self, request):
        # ustreamer style X-Timestamp: the first answer is a frame grabbed before the request.
        self.hits += 1
        ts = time.time() - (5.0 if self.hits == 1 else 0.0)
        return web.Response(body=jpeg(frame(60 if self.hits == 1 else 180)), content_type="image/jpeg",
                            headers={"X-Timestamp": f"{ts:.6f}"})

    async def stream(self, request):
        resp = web.StreamResponse(headers={"Content-Type": "multipart/x-mixed-replace;boundary=frame"})
        await resp.prepare(request)
        for _ in range(50):
            data = jpeg(frame(100))
            await resp.write(b"--frame\r\nContent-Type: image/jpeg\r\n\r\n" + data + b"\r\n")
            await asyncio.sleep(0.05)
        return resp

    async def slow(self, request):
        await asyncio.sleep(3)
        return web.Response(body=jpeg(frame(1)), content_type="image/jpeg")

    async def empty(self, request):
        return web.Response(body=b"", content_type="image/jpeg")

    async def webcams(self, request):
        return web.json_response({"result": {"webcams": [
            {"name": "chamber", "snapshot_url": "/stream"},
            {"name": "Head", "snapshot_url": "/snapshot"}]}})


async def with_server(fn):
    srv = Server()
    runner = web.AppRunner(srv.app)
    await runner.setup()
    site = web.TCPSite(runner, "127.0.0.1", 0)
    await site.start()
    port = site._server.sockets[0].getsockname()[1]
    try:
        return await fn(f"http://127.0.0.1:{port}", srv)
    finally:
        await runner.cleanup()


def test_http_snapshot_stream_timeout_and_empty():
    async def run(base, srv):
        cam = SnapshotCamera(f"{base}/snapshot")
        img = await cam.capture(time.monotonic())
        assert img.shape == (240, 320, 3)
        with pytest.raises(CameraError, match="stream.*not a snapshot"):
            await SnapshotCamera(f"{base}/stream").capture(time.monotonic(), timeout=2)
        with pytest.raises(CameraError, match="within"):
            await SnapshotCamera(f"{base}/slow").capture(time.monotonic(), timeout=0.5)
        with pytest.raises(CameraError, match="empty or truncated"):
            await SnapshotCamera(f"{base}/empty").capture(time.monotonic())
        with pytest.raises(CameraError, match="HTTP 404"):
            await SnapshotCamera(f"{base}/nothing").capture(time.monotonic())
        await cam.close()

    asyncio.run(with_server(run))


def test_http_refuses_a_frame_grabbed_before_the_capture():
    async def run(base, srv):
        cam = SnapshotCamera(f"{base}/stale")
        img = await cam.capture(time.monotonic())
        await cam.close()
        return float(np.median(img)), srv.hits

    value, hits = asyncio.run(with_server(run))
    assert hits == 2 and value > 150  # the stale first answer was dropped


def test_moonraker_webcam_by_name():
    async def run(base, srv):
        cam = MoonrakerWebcam("head", base)  # names match as Mainsail shows them, case-insensitive
        img = await cam.capture(time.monotonic())
        with pytest.raises(CameraError, match="chamber, Head"):
            await MoonrakerWebcam("nozzle", base).capture(time.monotonic())
        await cam.close()
        return img

    assert asyncio.run(with_server(run)).shape == (240, 320, 3)


class RecordingPrinter:
    """Stands in for the printer port (no physical printer here): records G-code sent."""

    def __init__(self):
        self.sent = []

    async def send(self, gcode, timeout):
        self.sent.append((time.monotonic(), gcode))


class FailingCamera:
    name = "broken"

    async def capture(self, after, timeout=None):
        raise CameraError("broken: returned no image")


def test_light_around_each_capture_and_off_after_a_failure(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), frame(50))
    printer = RecordingPrinter()
    lit = LitCamera(open_camera(f"files:{tmp_path}/*.png"), printer, "SET_LED LED=head WHITE=1",
                    "SET_LED LED=head WHITE=0", settle_s=0.05)

    async def run():
        t0 = time.monotonic()
        await lit.capture(t0)
        t1 = time.monotonic()
        with pytest.raises(CameraError):
            await LitCamera(FailingCamera(), printer, "ON", "OFF").capture(time.monotonic())
        return t0, t1

    t0, t1 = asyncio.run(run())
    assert [g for _, g in printer.sent] == ["SET_LED LED=head WHITE=1", "SET_LED LED=head WHITE=0", "ON", "OFF"]
    assert t1 - t0 >= 0.05  # the settle after the light came on
