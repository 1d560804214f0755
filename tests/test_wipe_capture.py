"""The wipe placed so that each layer's capture pose is its stroke's start (the paper's "image
capturing position" on the tower): placement, the fallbacks and their reasons, the controller
staying there for the wipe, and the time the simulator charges. The camera is the simulator's
head camera model (a physical camera cannot run here); the G-code is the bundled PrusaSlicer
bellows."""
from __future__ import annotations

import asyncio
import math
import re

import numpy as np
import pytest

from clp_klipper.control import steps
from clp_klipper.control.policy import Policy
from clp_klipper.control.ports import BedLimits
from clp_klipper.gcode.index import index_bytes, index_file
from clp_klipper.gcode.lineparse import parse_line
from clp_klipper.gcode.prepare import placement_line, prepare
from clp_klipper.gcode.wipe import capture_boxes, params_start, plan_wipe, union_bbox, wipe_params, wipe_stroke_from_params
from clp_klipper.hosts.sim import run_simulation, sim_camera_model
from clp_klipper.vision.camera import CameraModel, look_down_T_CN

LIFT = 1.0
SPAN = range(10, 15)


@pytest.fixture(scope="module")
def bellow(bundled_bellow):
    return index_file(str(bundled_bellow(0.2)))


@pytest.fixture(scope="module")
def cal(bellow):
    return sim_camera_model(bellow)


def _gap(a, b) -> float:
    dx = max(a[0] - b[2], b[0] - a[2], 0.0)
    dy = max(a[1] - b[3], b[1] - a[3], 0.0)
    return math.hypot(dx, dy)


def _wall(plan):
    h = plan.width / 2
    return (plan.x - h, plan.y - h, plan.x + plan.size + h, plan.y + plan.size + h)


def _first_xy(gcode: str) -> tuple[float, float]:
    for line in gcode.splitlines():
        g = parse_line(line)
        if g.command == "G1" and g.get("X") is not None:
            return float(g.get("X")), float(g.get("Y"))
    raise AssertionError("no XY move")


def test_every_capture_pose_is_the_stroke_start(bellow, cal):
    bed = BedLimits(*bellow.bed, 210.0)
    plan = plan_wipe(bellow, bed=bed, camera=cal, lift=LIFT)
    assert plan.at_capture and plan.start in ("A", "D") and plan.reason is None
    u = union_bbox(bellow)
    wall = _wall(plan)
    assert _gap(wall, u) >= plan.clearance - 1e-6                    # clear of the part (and its skirt)
    assert bed.xmin + 1 <= wall[0] and wall[2] <= bed.xmax - 1 and bed.ymin + 1 <= wall[1] and wall[3] <= bed.ymax - 1
    for lay in bellow.layers:
        if not any(len(lp.points) >= 3 for lp in lay.loops):
            continue
        params = wipe_params(plan, lay.index, lay.z, lay.height, lay.end_state)
        start = params_start(params)
        assert start == pytest.approx(plan.capture_xy, abs=1e-3)
        stroke = wipe_stroke_from_params(params)
        assert _first_xy(stroke) == pytest.approx(start, abs=1e-3)  # one stroke, from the capture pose
        assert stroke.count(" E") - stroke.count("G1 E") == 3
        pose = steps.wipe_start_pose(start, lay, cal, bed, LIFT)
        assert pose is not None and pose[2] == pytest.approx(lay.z + LIFT)  # the camera sees the layer from there
        assert _fits(cal, pose, lay)
    # the stroke ends at the corner nearer the part, where the next layer goes on
    end = _last_xy(wipe_stroke_from_params(wipe_params(plan, 3, 0.6, 0.2)))
    centre = ((u[0] + u[2]) / 2, (u[1] + u[3]) / 2)
    assert math.dist(end, centre) < math.dist(plan.capture_xy, centre)


def _last_xy(gcode):
    xy = None
    for line in gcode.splitlines():
        g = parse_line(line)
        if g.command == "G1" and g.get("X") is not None:
            xy = (float(g.get("X")), float(g.get("Y")))
    return xy


def _fits(cal, pose, lay):
    bb = steps.layer_bbox(lay)
    pts = np.array([[bb[0], bb[1], lay.z], [bb[2], bb[1], lay.z], [bb[2], bb[3], lay.z], [bb[0], bb[3], lay.z]])
    return cal.sees(pts, pose, margin_px=48)


def test_fallbacks_say_why(bellow, cal):
    # no calibration: beside the part, as before
    plain = plan_wipe(bellow)
    assert not plain.at_capture and "no camera calibration" in plain.reason
    assert plain.side == "right"
    # a part wider than the field of view: the layers are tiled, no single capture pose
    f = 25.0 * 56.0
    small = CameraModel((400, 300), np.array([[f, 0, 200], [0, f, 150], [0, 0, 1.0]]), np.zeros(5),
                        look_down_T_CN((0.0, -40.0, 55.0)))
    p = plan_wipe(bellow, camera=small)
    assert not p.at_capture and "wider than the camera's view" in p.reason and p.side == "right"
    # a bed edge: the capture pose (40 mm beyond the part's top) is off the bed
    bb = capture_boxes(bellow)
    top = max(b[3] for b in bb)
    bed = (0.0, 0.0, 250.0, top + 26.0)
    p = plan_wipe(bellow, bed=bed, camera=cal)
    assert not p.at_capture and "off the bed" in p.reason and "bed edge" in p.reason
    # the pose on the bed but no room for the square there
    xy = plan_wipe(bellow, camera=cal).capture_xy
    p = plan_wipe(bellow, bed=(0.0, 0.0, 250.0, xy[1] + 0.5), camera=cal)
    assert not p.at_capture and "would be off the bed" in p.reason
    # every fallback still keeps the old rules
    u = union_bbox(bellow)
    for q in (plain, p):
        assert _gap(_wall(q), u) >= q.clearance - 1e-6 and q.start is None


def test_prepare_and_layers_say_where_the_wipe_went(bellow, cal):
    from clp_klipper.commands.layers import summary
    from clp_klipper.hosts.moonraker.preflight import wipe_check

    res = prepare(bellow, camera=cal)
    line = placement_line(res.data)
    assert line.startswith("wipe at the capture pose") and f"corner {res.plan.start}" in line
    assert all("START=" + res.plan.start in w for w in re.findall(rb"^WIPE_Z [^\n]*", res.data, re.M)[:3]
               for w in [w.decode()])
    pf = index_bytes(res.data)
    assert summary(pf)["wipe"] == line
    ok = wipe_check(res.data, BedLimits(0, 0, 250, 210, 210))
    assert ok.ok and "capture pose" in ok.message
    old = prepare(bellow)
    assert "beside the part" in placement_line(old.data) and "no camera calibration" in placement_line(old.data)
    assert "START=" not in old.data.decode()
    assert "no camera calibration" in wipe_check(old.data, BedLimits(0, 0, 250, 210, 210)).message
    with pytest.raises(Exception, match="START"):
        wipe_stroke_from_params({**wipe_params(res.plan, 2, 0.4, 0.2), "START": "B"})


def _sim(pf, wipe, mode="shadow", preset="medium", **pol):
    policy = Policy.from_dict({"settle_s": 0.2, **pol})
    return asyncio.run(run_simulation(pf, preset_name=preset, seed=1, mode=mode, policy=policy, layers=SPAN, wipe=wipe))


def test_simulator_captures_at_the_wipe_start_and_goes_on_from_there(bellow):
    after = _sim(bellow, "capture")
    before = _sim(bellow, "beside")
    pr = after["_objects"]["printer"]
    assert after["violations"] == 0 and before["violations"] == 0, pr.violations
    recs = after["_objects"]["records"]
    assert all(r.at_wipe and r.judged for r in recs)
    assert after["wipe"]["at_capture"] and after["wipe"]["strokes"] == len(SPAN)
    for r in recs:
        d = r.durations_s
        # no move of the inspection's own: the way to the capture pose is the wipe's travel
        assert d["move"] == 0.0 and d["wipe_travel"] > 0 and d["settle"] == pytest.approx(0.2)
    # what the controller sent at the end of each layer: modes only, no way back to the layer end
    blocks = [b for b in pr.sent if not b.startswith("G4 ")]
    assert len(blocks) == 2 * len(SPAN)           # per layer: the move to the capture pose, then the modes
    for there, stay in zip(blocks[::2], blocks[1::2]):
        assert re.search(r"\bG1 [^\n]*X", there)
        assert not re.search(r"\bG1 [^\n]*[XYZ]", stay) and stay.startswith("G90")
    # the wipe's own travel from the capture pose is only its Z: far shorter than from the layer end
    assert after["wipe"]["travel_s_per_layer"] < 0.25 < before["wipe"]["travel_s_per_layer"]
    assert all(not r.at_wipe for r in before["_objects"]["records"])
    # the whole time a layer adds, on the printer's clock (detection is host time: left out here)
    def clock_s(res):
        w = res["wipe"]
        recs = res["_objects"]["records"]
        insp = np.mean([sum(v for k, v in r.durations_s.items() if k != "detect") for r in recs])
        return insp + w["travel_s_per_layer"] + w["stroke_s_per_layer"] + w["next_travel_s_per_layer"]

    assert clock_s(after) < clock_s(before) - 0.5
    ins = np.mean([r.durations_s["move"] + r.durations_s["settle"] + r.durations_s["capture"] for r in recs])
    assert ins <= 0.5 - 0.1    # room left for the detection within the 0.5 s a clean layer may take


def test_a_corrected_layer_comes_back_to_the_wipe_start(bellow):
    res = _sim(bellow, "capture", mode="closed", preset="poor", threshold=1)
    pr = res["_objects"]["printer"]
    recs = res["_objects"]["records"]
    assert res["violations"] == 0, pr.violations
    corrected = [r for r in recs if r.corrected]
    assert corrected, "the poor preset corrects some layer"
    for r in corrected:
        assert r.at_wipe and r.durations_s["move"] > 0       # back to the capture pose after the pass
    assert res["wipe"]["strokes"] == len(SPAN)


def test_clp_layers_says_where_the_wipe_would_go(bundled_bellow, cal, tmp_path, capsys):
    import argparse

    from clp_klipper.commands import layers

    path = tmp_path / "cal.yaml"
    cal.save(str(path))
    args = argparse.Namespace(file=str(bundled_bellow(0.2)), json=False, calibration=str(path), lift=1.0)
    assert layers.run(args) == 0
    assert "wipe: wipe at the capture pose: every stroke starts at" in capsys.readouterr().out
    args.calibration, args.json = None, True
    assert layers.run(args) == 0
    assert '"wipe"' not in capsys.readouterr().out       # unprepared and no camera: nothing to say
