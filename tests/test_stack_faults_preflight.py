"""Preflight checks (hosts/moonraker/preflight.py) on real files, without the stack:
the pure checks take Klipper's configfile settings, the bed, the indexed file and
the calibration, and say what is missing; the camera probe is fed by a stand-in camera object
(no camera here). (The same checks at print start on the
real stack: tests/test_stack_faults_camera.py.)"""
from __future__ import annotations

import asyncio

import numpy as np

from clp_klipper.control.ports import BedLimits
from clp_klipper.hosts.moonraker import preflight as pre

BED = BedLimits(0, -4, 250, 210, 210)
BASE = {"respond": {}, "clp_hold": {}, "pause_resume": {}, "virtual_sdcard": {"path": "/x"},
        "gcode_macro pause": {"rename_existing": "PAUSE_BASE"}}


def _pf(path):
    from clp_klipper.gcode.index import index_file
    return index_file(path)


def test_config_checks_follow_what_the_file_uses():
    names = lambda cs: {c.name: c.ok for c in cs}  # noqa: E731
    assert names(pre.config_checks(BASE, False, False)) == {"respond": True, "clp_hold": True}
    got = pre.config_checks({"clp_hold": {}}, True, True)
    assert names(got) == {"respond": False, "clp_hold": True, "gcode_arcs": False, "firmware_retraction": False}
    # the layer hold is the [clp_hold] extra: without it no layer can be held
    hold = next(c for c in pre.config_checks({"respond": {}, "pause_resume": {}}, False, False) if c.name == "clp_hold")
    assert not hold.ok and "[clp_hold] missing" in hold.message and "install.sh" in hold.message
    arcs = next(c for c in got if c.name == "gcode_arcs")
    assert "add [gcode_arcs]" in arcs.message and "G2/G3" in arcs.message
    assert pre.config_checks({**BASE, "gcode_arcs": {}, "firmware_retraction": {}}, True, True)[-1].ok


def test_arcs_file_needs_gcode_arcs(corpus):
    pf = _pf(corpus("prusaslicer274_screw_arcs.gcode"))
    assert pf.uses_arcs
    checks = pre.run_checks(pf, BASE, BED, None, "camera calibration x.yaml not found", 1.0)
    failed = {c.name for c in checks if not c.ok}
    assert failed == {"hooks", "gcode_arcs", "calibration"}      # not prepared, no [gcode_arcs], no calibration
    assert "clp prepare" in next(c.message for c in checks if c.name == "hooks")
    assert not pre.summary(checks)["ok"] and "inspection is off" in pre.summary(checks)["message"]


def test_wipe_square_and_capture_pose_on_the_bed(tmp_path, bundled_bellow):
    from clp_klipper.gcode.prepare import prepare_file
    from clp_klipper.hosts.sim import sim_camera_model

    src = tmp_path / "b.gcode"
    src.write_bytes(bundled_bellow(0.3).read_bytes())
    prepare_file(src, keep_original=False)
    pf = _pf(src)
    cal = sim_camera_model(pf)
    ok = pre.run_checks(pf, BASE, BED, cal, None, 1.0)
    assert all(c.ok for c in ok), [c for c in ok if not c.ok]
    sq = pre.wipe_squares(pf.data)
    assert sq and all("SIZE" in p for p in sq)
    small = BedLimits(0, 0, sq[0]["X"] + sq[0]["SIZE"] - 1, 300, 300)
    w = pre.wipe_check(pf.data, small)
    assert not w.ok and "leaves the bed" in w.message
    tiny = BedLimits(0, 0, 60, 60, 300)      # the part (around X 125) is off this bed
    pose = pre.pose_check(pf.layers, cal, tiny, 1.0)
    assert not pose.ok and "outside the bed" in pose.message


def test_camera_probe_messages():
    from clp_klipper.errors import CameraError
    from clp_klipper.vision.camera import CameraModel

    cal = CameraModel.from_dict({"image_size": [64, 48], "camera_matrix": [[50, 0, 32], [0, 50, 24], [0, 0, 1]],
                                 "dist_coeffs": [0, 0, 0, 0, 0],
                                 "T_camera_nozzle": [[1, 0, 0, 0], [0, -1, 0, 40], [0, 0, -1, 56], [0, 0, 0, 1]]})

    class Cam:
        def __init__(self, frame=None, exc=None, delay=0.0):
            self.frame, self.exc, self.delay = frame, exc, delay

        async def capture(self, after, timeout=None):
            await asyncio.sleep(self.delay)
            if self.exc:
                raise self.exc
            return self.frame

    rng = np.random.default_rng(1)
    good = rng.integers(40, 200, (48, 64, 3), dtype=np.uint8)
    run = lambda cam: asyncio.run(pre.probe_camera(cam, cal, 0.3))  # noqa: E731
    assert run(Cam(good)).ok
    assert "black frame" in run(Cam(np.zeros((48, 64, 3), np.uint8))).message
    assert "no frame within 0.3 s" in run(Cam(good, delay=2.0)).message
    assert "does not answer: HTTP 404" in run(Cam(exc=CameraError("HTTP 404"))).message
    assert "calibration is for 64x48" in run(Cam(good[:40])).message
