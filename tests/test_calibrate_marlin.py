"""The target and `clp calibrate extrinsics capture --serial` on a Marlin-like firmware behind a real pty.

Real: the pty, pyserial, the project's Marlin link (numbered, checksummed lines,
ok flow control). Not real (cannot run here): the printer and the camera. The
firmware is clp's FakeFirmware; the camera is a local HTTP snapshot server that
renders the printed target from where that firmware's head *is* at the moment
of the shot, so a photo is only right if the head really went to its pose.
"""
from __future__ import annotations

import json

import pytest

import calibrate_synth as S
from clp_klipper.cli import main
from clp_klipper.hosts.marlin.fakefw import FakeFirmware
from clp_klipper.vision import calibrate as cal
from clp_klipper.vision.camera import CameraModel


@pytest.fixture()
def firmware():
    fw = FakeFirmware(delay=0.0, heat_rate=5000.0)
    fw.start()
    yield fw
    fw.stop()


def _camera(fw, spec):
    return S.serve_target_camera(lambda: (fw.pos["X"], fw.pos["Y"], fw.pos["Z"]), spec, ".png")


def test_print_target_then_capture_over_serial_then_solve(firmware, tmp_path, capsys):
    gcode, pf, calf = tmp_path / "target.gcode", tmp_path / "poses.json", tmp_path / "cal.yaml"
    S.rough_guess(S.true_camera()).save(calf)
    assert main(["calibrate", "extrinsics", "target", "-o", str(gcode), "--poses", str(pf), "--calibration", str(calf),
                 "--center", "120,100", "--flavor", "marlin"]) == 0
    capsys.readouterr()
    spec, poses = cal.load_poses_document(pf.read_text())
    srv, shots = _camera(firmware, spec)
    try:
        snap = f"http://127.0.0.1:{srv.server_address[1]}/snapshot"
        # print the target and tour the poses over one connection (opening the port resets a real board)
        assert main(["calibrate", "extrinsics", "capture", "--poses", str(pf), "--serial", firmware.path, "--camera", snap,
                     "--print", str(gcode), "-o", str(tmp_path / "shots"), "--settle", "0"]) == 0
        assert capsys.readouterr().out.count("-> ") == len(poses)
        # the firmware ran every line of the target file, in order
        sent = [ln.split(";")[0].strip() for ln in gcode.read_text().splitlines()]
        got = [c for c in firmware.numbered() if not c.startswith("M110")]
        assert got[:len([c for c in sent if c])] == [c for c in sent if c]
        assert any(c.startswith("SET_IDLE_TIMEOUT") or c.startswith("M84 S1800") for c in got)
        assert main(["calibrate", "extrinsics", "capture", "--poses", str(pf), "--camera", snap, "-o", str(tmp_path / "x")]) == 1
        assert "--moonraker URL (Klipper) or --serial PORT (Marlin)" in capsys.readouterr().err
    finally:
        srv.shutdown()
    it = iter(shots)
    for p in poses:
        assert any(q == pytest.approx(p, abs=1e-2) for q in it), f"no photo taken at {p}"
    assert firmware.pos["Z"] == pytest.approx(max(p[2] for p in poses) + 5.0)
    images = sorted(str(x) for x in (tmp_path / "shots").glob("pose*.png"))
    assert main(["calibrate", "extrinsics", "solve", "--calibration", str(calf), "--poses", str(pf), *images, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["views_used"] == len(poses)
    dmm, ddeg = S.pose_error(CameraModel.from_yaml(calf).T_camera_nozzle, S.true_T_CN())
    assert dmm < 0.2 and ddeg < 0.2
