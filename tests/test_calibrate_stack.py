"""`clp calibrate extrinsics capture` against real Klippy + Moonraker.

Real: Klippy (file-output mode), Moonraker, its G-code API, homing and the
moves. Not real (cannot run here): the camera. It is a local HTTP snapshot
server that asks Moonraker where the head is *now* and renders the printed
target as the synthetic head camera would see it from there, so the photos
are only right if the printer really went to each pose before the shot.
"""
from __future__ import annotations

import asyncio
import json
import urllib.request

import pytest

import calibrate_synth as S
from clp_klipper.cli import main
from clp_klipper.errors import PrinterError
from clp_klipper.hosts.moonraker.http_printer import MoonrakerHttpPrinter
from clp_klipper.vision import calibrate as cal
from clp_klipper.vision.camera import CameraModel
from stack import Stack

pytestmark = pytest.mark.stack


def _camera_server(moonraker: str, spec: cal.TargetSpec):
    def head():
        with urllib.request.urlopen(f"{moonraker}/printer/objects/query?gcode_move=gcode_position", timeout=10) as r:
            return json.loads(r.read())["result"]["status"]["gcode_move"]["gcode_position"][:3]

    return S.serve_target_camera(head, spec, ".jpg")


def test_capture_on_klipper_then_solve(tmp_path, capsys):
    spec = cal.TargetSpec.for_nozzle(0.4, center=(120.0, 100.0))
    poses = cal.capture_poses(spec, S.rough_guess(S.true_camera()), (0, 0, 250, 210))
    pf = tmp_path / "poses.json"
    pf.write_text(json.dumps(cal.poses_document(spec, poses)))
    calf = tmp_path / "cal.yaml"
    S.rough_guess(S.true_camera()).save(calf)
    with Stack(tmp_path, with_component=False) as st:
        srv, shots = _camera_server(st.url, spec)
        try:
            snap = f"http://127.0.0.1:{srv.server_address[1]}/snapshot"
            # not homed: refused before anything moves
            assert main(["calibrate", "extrinsics", "capture", "--poses", str(pf), "--moonraker", st.url,
                         "--camera", snap, "-o", str(tmp_path / "shots")]) == 1
            assert "not homed" in capsys.readouterr().err
            st.gcode("G28")
            assert main(["calibrate", "extrinsics", "capture", "--poses", str(pf), "--moonraker", st.url,
                         "--camera", snap, "-o", str(tmp_path / "shots"), "--settle", "0"]) == 0
            out = capsys.readouterr().out
            assert out.count("-> ") == len(poses)
            # the head ends up at the safe height above every pose
            end = st.query("gcode_move")["gcode_move"]["gcode_position"]
            assert end[2] == pytest.approx(max(p[2] for p in poses) + 5.0)
        finally:
            srv.shutdown()
    # every photo was taken where its pose says (the server saw the head there)
    # (the snapshot source may fetch more than once per photo: the poses must appear, in order)
    it = iter(shots)
    for p in poses:
        assert any(q == pytest.approx(p, abs=1e-3) for q in it), f"no photo taken at {p}"
    images = sorted(str(x) for x in (tmp_path / "shots").glob("pose*.png"))
    assert main(["calibrate", "extrinsics", "solve", "--calibration", str(calf), "--poses", str(pf), *images, "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    dmm, ddeg = S.pose_error(CameraModel.from_yaml(calf).T_camera_nozzle, S.true_T_CN())
    assert dmm < 0.2 and ddeg < 0.2 and res["views_used"] == len(poses)


def test_http_printer_port_on_klipper(tmp_path):
    """The Printer port `capture` moves the head with: what real Klipper reports and refuses
    through it, and a print that owns the toolhead (paused by its own PAUSE) is never moved."""
    async def tour(url: str) -> None:
        async with MoonrakerHttpPrinter(url) as p:
            assert "x" not in await p.homed_axes()
            bed = await p.bed_limits()
            assert (bed.xmax, bed.ymax, bed.zmax) == (250.0, 210.0, 210.0)
            with pytest.raises(PrinterError, match="Must home axis first"):
                await p.send("G90\nG1 X10 F600", 30.0)
            await p.send("G28\nG90\nG1 X20 Y30 Z15 F6000", 60.0)
            assert "xyz" in await p.homed_axes()
            assert (await p.state()).position == pytest.approx((20.0, 30.0, 15.0))
            with pytest.raises(PrinterError, match="Move out of range"):
                await p.send(f"G1 X{bed.xmax + 10:g} F600", 30.0)
            await p.notify('port "check";done')

    async def refused(url: str) -> tuple[str, tuple]:
        async with MoonrakerHttpPrinter(url) as p:
            with pytest.raises(PrinterError, match="a print is paused"):
                await p.send("G90\nG1 X100 Y100 F6000", 30.0)
            await asyncio.sleep(1.0)   # the user's PAUSE may still be parking: it is not our move either way
            st = await p.state()
            assert st.position[:2] != pytest.approx((100.0, 100.0), abs=1.0)
            return st.state, st.position

    with Stack(tmp_path, with_component=False) as st:
        asyncio.run(tour(st.url))
        assert any("clp: port 'check' done" in e["message"] for e in st.gcode_store())
        src = tmp_path / "pauses.gcode"
        src.write_text("G28\nG90\nG1 Z5 F600\nPAUSE\nG1 X60 Y60 F3000\n")
        st.upload(src)
        st.post("/printer/print/start", filename=src.name)
        st.wait_print_state("paused")
        state, _ = asyncio.run(refused(st.url))
        assert state == "paused"
        st.post("/printer/print/cancel")
        st.wait_print_state("cancelled", "complete", "standby")
