"""`clp render` and `clp detect` end to end on the bundled bellows G-code and the example calibration."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from clp_klipper.cli import main

CAL = str(Path(__file__).resolve().parent.parent / "config" / "camera.example.yaml")


@pytest.fixture(scope="module")
def rendered(bundled_bellow, tmp_path_factory):
    d = tmp_path_factory.mktemp("vision-cli")
    gcode = str(bundled_bellow(0.2))
    img, truth = str(d / "l60.jpg"), str(d / "l60.json")     # JPEG, as cameras deliver
    rc = main(["render", "--gcode", gcode, "--layer", "60", "--calibration", CAL, "--defects", "3",
               "--defect-size", "0.6,3", "--colour", "blue", "--light", "random", "--seed", "4", "-o", img, "--truth", truth])
    assert rc == 0
    return d, gcode, img, json.loads(Path(truth).read_text())


def test_render_writes_image_and_truth(rendered):
    d, _, img, truth = rendered
    frame = cv2.imread(img)
    assert frame.shape == (2160, 3840, 3)
    assert len(truth["defects"]) == 3 and truth["layer"] == 60
    for t in truth["defects"]:
        assert {"x_mm", "y_mm", "size_mm", "centroid_px"} <= set(t)
    assert not list(d.glob("*.tmp*"))


def test_detect_json_finds_the_rendered_defects(rendered, capsys):
    d, gcode, img, truth = rendered
    ann = str(d / "ann.png")
    capsys.readouterr()
    rc = main(["detect", img, "--gcode", gcode, "--layer", "60", "--calibration", CAL, "--json", "--annotate", ann])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert {"count", "defects", "threshold", "quality", "elapsed_ms"} <= set(out)
    # the tally: round holes one each, gaps along the lines by their length
    assert out["quality"] == "ok" and out["count"] == len(out["defects"]) + sum(g["weight"] for g in out["gaps"])
    assert out["holes"] == len(out["defects"])
    for t in truth["defects"]:
        near = [x for x in out["defects"] + out["gaps"] if np.hypot(x["x_mm"] - t["x_mm"], x["y_mm"] - t["y_mm"]) < 0.3]
        assert near, f"{t} not found in {out['defects']} / {out['gaps']}"
        assert {"x_mm", "y_mm", "centroid_px"} <= set(near[0])
        assert {"area_mm2", "area_px"} <= set(near[0]) or {"length_mm", "width_mm", "weight"} <= set(near[0])
    a = cv2.imread(ann)
    assert a is not None and a.shape[0] < 2160             # a crop around the layer
    # the defects are boxed in red
    assert np.count_nonzero((a[:, :, 2] > 200) & (a[:, :, 1] < 40) & (a[:, :, 0] < 40)) > 100


def test_detect_with_explicit_pose_and_fixed_mode(rendered, capsys):
    _, gcode, img, truth = rendered
    pose = ",".join(str(v) for v in truth["pose"])
    capsys.readouterr()
    rc = main(["detect", img, "--gcode", gcode, "--layer", "60", "--calibration", CAL, "--pose", pose, "--mode", "fixed"])
    text = capsys.readouterr().out
    assert rc == 0 and "mode fixed" in text and "layer 60" in text
    rc = main(["detect", img, "--gcode", gcode, "--layer", "60", "--calibration", CAL, "--coverage", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["count"] >= len(truth["defects"]) and out["mask_px"] > 0


def test_detect_cannot_judge_a_black_frame(rendered, capsys):
    d, gcode, img, _ = rendered
    black = str(d / "black.png")
    cv2.imwrite(black, np.zeros((2160, 3840, 3), np.uint8))
    rc = main(["detect", black, "--gcode", gcode, "--layer", "60", "--calibration", CAL, "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 3 and out["count"] is None and "black" in out["quality"]


@pytest.mark.parametrize("args,msg", [
    (["detect", "/nonexistent.png"], "not found"),
    (["detect", "{gcode}"], "cannot read"),
    (["detect", "{img}", "--layer", "999"], "no layer 999"),
    (["detect", "{img}", "--pose", "1,2"], "--pose must be X,Y,Z"),
    (["detect", "{img}", "--pose", "125,140,1"], "not above the layer"),
    (["detect", "{img}", "--min-defect-mm", "9"], "bad detection settings"),
    (["render", "-o", "{d}/x.png", "--colour", "plaid"], "unknown colour"),
    (["render", "-o", "{d}/x.png", "--defect-size", "3"], "--defect-size"),
    (["render", "-o", "/nonexistent-dir/x.png"], "cannot write"),
])
def test_bad_input_one_line_errors(rendered, capsys, args, msg):
    d, gcode, img, _ = rendered
    full = [a.format(gcode=gcode, img=img, d=d) for a in args]
    if "--layer" not in full:
        full += ["--layer", "60"]
    full += ["--gcode", gcode, "--calibration", CAL]
    capsys.readouterr()
    rc = main(full)
    err = capsys.readouterr().err
    assert rc == 1 and msg in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_missing_calibration_is_one_line(rendered, capsys):
    _, gcode, img, _ = rendered
    rc = main(["detect", img, "--gcode", gcode, "--layer", "60", "--calibration", "/nope.yaml"])
    err = capsys.readouterr().err
    assert rc == 1 and "not found" in err
