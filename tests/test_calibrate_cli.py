"""`clp calibrate` end to end on files: board views -> intrinsics -> target -> solve -> check."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml

import calibrate_synth as S
from clp_klipper.cli import main
from clp_klipper.vision import calibrate as cal
from clp_klipper.vision.camera import CameraModel


def _write(tmp, views):
    paths = []
    for name, img in views:
        p = tmp / name
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    return paths


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("calcli")
    return tmp, _write(tmp, S.board_views(12, seed=3))


def test_round_trip(work, capsys):
    tmp, boards = work
    calf = tmp / "cal.yaml"
    # intrinsics: a new file with a rough, flagged T_camera_nozzle
    assert main(["calibrate", "intrinsics", *boards, "-o", str(calf), "--camera-offset", "0,-40,55"]) == 0
    out = capsys.readouterr().out
    assert "intrinsics from 12 of 12 images" in out and "rough guess" in out
    m = CameraModel.from_yaml(calf)
    assert np.abs(m.camera_matrix[0, 0] / S.K_TRUE[0, 0] - 1) < 0.01
    raw = yaml.safe_load(calf.read_text())
    assert raw["calibration"]["extrinsics"]["calibrated"] is False
    assert raw["calibration"]["intrinsics"]["views"] == 12

    # the target and its poses, planned from the intrinsics and a guessed offset and tilt
    gcode, poses_f = tmp / "target.gcode", tmp / "poses.json"
    assert main(["calibrate", "extrinsics", "target", "-o", str(gcode), "--poses", str(poses_f), "--calibration", str(calf),
                 "--camera-offset", "0,-40,55", "--tilt", "8", "--center", "120,100", "--visit", "pause"]) == 0
    assert "15 capture poses" in capsys.readouterr().out
    assert gcode.read_text().count("\nPAUSE\n") == 15
    spec, poses = cal.load_poses_document(poses_f.read_text())

    # the user prints it and captures at the poses (rendered here with the true camera)
    shots = _write(tmp, S.target_views(spec, poses))
    assert main(["calibrate", "extrinsics", "solve", "--calibration", str(calf), "--poses", str(poses_f), *shots,
                 "--json", "--annotate", str(tmp / "ann")]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["views_used"] == 15 and rep["residual_mm_rms"] < 0.05
    m2 = CameraModel.from_yaml(calf)
    dmm, ddeg = S.pose_error(m2.T_camera_nozzle, S.true_T_CN())
    assert dmm < 0.2 and ddeg < 0.2
    assert np.allclose(m2.camera_matrix, m.camera_matrix)
    assert yaml.safe_load(calf.read_text())["calibration"]["extrinsics"]["calibrated"] is True
    assert len(list((tmp / "ann").glob("*.solve.png"))) == 15

    # re-running intrinsics keeps the solved T_camera_nozzle
    assert main(["calibrate", "intrinsics", *boards, "-o", str(calf)]) == 0
    assert "kept T_camera_nozzle" in capsys.readouterr().out
    assert np.allclose(CameraModel.from_yaml(calf).T_camera_nozzle, m2.T_camera_nozzle)

    # check: px/mm, the overlay, and how far off it is
    p = poses[0]
    ann = tmp / "check.png"
    assert main(["calibrate", "check", shots[0], "--calibration", str(calf), "--pose", f"{p[0]},{p[1]},{p[2]}",
                 "--target", str(poses_f), "-o", str(ann), "--json"]) == 0
    chk = json.loads(capsys.readouterr().out)
    assert chk["target"]["found"] and chk["target"]["error_mm_rms"] < 0.05
    assert chk["px_per_mm"] == pytest.approx(S.true_camera().px_per_mm(p, spec.z_top), rel=0.01)
    assert cv2.imread(str(ann)).shape == (720, 1280, 3)

    # the same check from the target's own G-code, read by the layer index: its squares' outer loops
    assert main(["calibrate", "check", shots[0], "--calibration", str(calf), "--pose", f"{p[0]},{p[1]},{p[2]}",
                 "--gcode", str(gcode), "--layer", "2", "-o", str(tmp / "check2.png"), "--json"]) == 0
    chk2 = json.loads(capsys.readouterr().out)
    assert chk2["plane_z"] == pytest.approx(spec.z_top) and chk2["px_per_mm"] == pytest.approx(chk["px_per_mm"], rel=1e-3)
    assert main(["calibrate", "check", shots[0], "--calibration", str(calf), "--pose", "1,2,3", "--gcode", str(gcode)]) == 1
    assert "--gcode needs --layer" in capsys.readouterr().err


def test_bad_input_is_one_line_and_leaves_files_alone(work, tmp_path, capsys):
    _, boards = work
    calf = tmp_path / "cal.yaml"
    CameraModel.example().save(calf)
    before = calf.read_bytes()
    assert main(["calibrate", "intrinsics", *boards[:3], "-o", str(calf)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "found in 3 of 3 images, 10 needed" in err
    assert calf.read_bytes() == before
    notcal = tmp_path / "notes.yaml"
    notcal.write_text("hello: world\n")
    assert main(["calibrate", "intrinsics", *boards, "-o", str(notcal)]) == 1
    assert "not a calibration file" in capsys.readouterr().err and notcal.read_text() == "hello: world\n"
    assert main(["calibrate", "intrinsics", str(tmp_path / "missing.png"), "-o", str(calf)]) == 1
    assert "not found" in capsys.readouterr().err
    # check with an image from another camera mode
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((480, 640, 3), np.uint8))
    poses = tmp_path / "p.json"
    poses.write_text(json.dumps(cal.poses_document(cal.TargetSpec.for_nozzle(0.4), [(125, 105, 5)])))
    assert main(["calibrate", "check", str(small), "--calibration", str(calf), "--pose", "1,2,3", "--target", str(poses)]) == 1
    assert "640x480" in capsys.readouterr().err
    assert main(["calibrate", "check", str(small), "--calibration", str(calf), "--pose", "1,2", "--target", str(poses)]) == 1
    assert "--pose must be 3" in capsys.readouterr().err
    assert main(["calibrate", "extrinsics", "solve", "--calibration", str(calf), "--poses", str(calf), str(small)]) == 1
    assert "not valid JSON" in capsys.readouterr().err
    assert calf.read_bytes() == before
