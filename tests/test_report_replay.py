"""`clp replay`: the recorded frames judged again (real detection, real OpenCV) with other settings."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from clp_klipper.cli import main as clp
from clp_klipper.commands.replay import cropped_camera, replay
from clp_klipper.errors import ClpError

from report_fixture import capture_pose, fixture_camera, make_report, parse, roi_of

COUNTS = [0, 4, 2, 1, 3, 0, 6, 2, 5, 3, 0, 1]    # layer 5's frame is lost (not judged) by the fixture


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return make_report(tmp_path_factory.mktemp("replay") / "print", counts=COUNTS, threshold=3)


def _recorded(folder):
    return json.loads((folder / "report.json").read_text())


def test_recorded_settings_reproduce_the_print(folder):
    res = replay(folder)
    s = res["summary"]
    assert s["layers"] == 12 and s["replayed"] == 11 and s["not_replayable"] == 1
    assert s["newly_corrected"] == s["no_longer_corrected"] == 0
    # The saved JPEG crops, placed with the recorded pose and crop box, give the recorded counts.
    assert s["baseline_agrees"] == 11
    assert s["defects_replay"] == s["defects_recorded"] == sum(c for i, c in enumerate(COUNTS) if i != 4)
    assert s["defects_found"] == s["defects_lost"] == 0
    lost = next(l for l in res["layers"] if l["index"] == 5)
    assert lost["change"] == "not replayable" and "camera" in lost["note"]


def test_lower_threshold_corrects_more_layers(folder):
    res = replay(folder, threshold=2)
    newly = sorted(l["index"] for l in res["layers"] if l["change"] == "newly corrected")
    assert newly == [i + 1 for i, c in enumerate(COUNTS) if c == 2]      # layers 3 and 8
    s = res["summary"]
    assert s["corrected_replay"] == s["corrected_recorded"] + len(newly) and s["no_longer_corrected"] == 0
    for l in res["layers"]:
        if l["change"] == "newly corrected":
            assert l["replay"]["defects_after"] is None     # never ironed in the print: no frame after


def test_higher_threshold_corrects_fewer(folder):
    res = replay(folder, threshold=5)
    gone = sorted(l["index"] for l in res["layers"] if l["change"] == "no longer corrected")
    assert gone == [i + 1 for i, c in enumerate(COUNTS) if 3 <= c < 5 and i != 4]   # layers 2 and 10
    kept = [l for l in res["layers"] if l["change"] == "same" and l["replay"]["corrected"]]
    assert sorted(l["index"] for l in kept) == [7, 9]
    # Their passes were replayed on the frames after ironing.
    assert all(l["replay"]["passes"] == 1 and l["replay"]["defects_after"] is not None for l in kept)


def test_size_limit_loses_defects(folder):
    # The fixture's holes are 0.9 mm wide: a 1.2 mm minimum drops every one of them.
    res = replay(folder, detect={"min_defect_mm": 1.2})
    s = res["summary"]
    assert s["defects_replay"] == 0 and s["defects_lost"] == s["defects_recorded"] > 0
    assert s["corrected_replay"] == 0 and s["no_longer_corrected"] == s["corrected_recorded"]


def test_fixed_gray_level(folder):
    # Fixed mode: holes are gray ~25; a cut at gray 10 sees none, at 120 all of them.
    dark = replay(folder, detect={"mode": "fixed", "threshold": 10})
    assert dark["summary"]["defects_replay"] == 0
    bright = replay(folder, detect={"mode": "fixed", "threshold": 120})
    assert bright["summary"]["defects_replay"] == bright["summary"]["defects_recorded"]


def test_gray_level_needs_fixed_mode(folder):
    with pytest.raises(ClpError, match="--mode fixed"):
        replay(folder, detect={"threshold": 60})


def test_found_defects_are_the_ones_the_print_missed(tmp_path):
    d = make_report(tmp_path / "p", counts=[4, 2, 0], threshold=3)
    rep = _recorded(d)
    missed = rep["layers"][1]["inspections"][0].pop()          # as if the print's detection had missed it
    rep["layers"][1]["defects_before"] = 1
    (d / "report.json").write_text(json.dumps(rep))
    res = replay(d)
    lay = res["layers"][1]
    assert len(lay["found"]) == 1 and not lay["lost"]
    assert abs(lay["found"][0]["x_mm"] - missed["x_mm"]) < 0.3 and abs(lay["found"][0]["y_mm"] - missed["y_mm"]) < 0.3


def test_profile_and_shadow_print(tmp_path):
    d = make_report(tmp_path / "p", counts=[3, 4, 0], threshold=3)
    rep = _recorded(d)
    rep["settings"]["shadow"] = True
    for l in rep["layers"]:         # a shadow print: nothing sent, would_correct recorded
        l["would_correct"] = l["corrected"]
    (d / "report.json").write_text(json.dumps(rep))
    res = replay(d, profile="tpu95a")          # threshold 4
    assert res["replay_settings"]["threshold"] == 4 and res["replay_settings"]["profile"] == "tpu95a"
    assert [l["change"] for l in res["layers"]] == ["no longer corrected", "same", "same"]


def test_crop_camera_projects_like_the_full_frame():
    cam = fixture_camera()
    z = 1.0
    roi = roi_of(cam, z)
    crop = cropped_camera(cam, roi)
    pts = [[120.0, 100.0], [131.0, 108.0]]
    full = cam.project_xy(pts, z, capture_pose(z))
    part = crop.project_xy(pts, z, capture_pose(z))
    assert (abs(full - part - [roi[0], roi[1]]) < 1e-9).all()
    assert crop.image_size == (roi[2] - roi[0], roi[3] - roi[1])


def test_frames_without_geometry_are_not_replayable(tmp_path):
    d = make_report(tmp_path / "p", counts=[4, 1], threshold=3)
    rep = _recorded(d)
    for l in rep["layers"]:
        del l["captures"]
    (d / "report.json").write_text(json.dumps(rep))
    res = replay(d)
    assert all(l["change"] == "not replayable" and "capture geometry" in l["note"] for l in res["layers"])


def test_no_calibration_is_one_clear_error(tmp_path, capsys):
    d = make_report(tmp_path / "p", counts=[4], threshold=3)
    (d / "camera.yaml").unlink()
    rep = _recorded(d)
    del rep["settings"]["calibration"]
    (d / "report.json").write_text(json.dumps(rep))
    with pytest.raises(ClpError, match="--calibration"):
        replay(d)
    assert clp(["replay", str(d)]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    cal = tmp_path / "cal.yaml"
    fixture_camera().save(cal)
    assert clp(["replay", str(d), "--calibration", str(cal), "--json"]) == 0


def test_cli_json_and_page(folder, capsys):
    before = (folder / "report.json").read_bytes()
    assert clp(["replay", str(folder), "--threshold", "2", "--json", "--html"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert set(res) >= {"report", "file", "recorded_settings", "replay_settings", "layers", "summary", "html"}
    assert res["replay_settings"]["threshold"] == 2 and res["recorded_settings"]["threshold"] == 3
    lay = res["layers"][2]
    assert set(lay) >= {"index", "z", "recorded", "replay", "baseline", "change", "found", "lost", "frames", "note"}
    assert set(lay["replay"]) >= {"judged", "defects", "corrected", "passes", "defects_after"}
    assert lay["change"] == "newly corrected"
    page = parse(Path(res["html"]))
    assert not page.errors and page.find("svg") and not page.find("script")
    text = " ".join(page.text)
    assert "newly corrected" in text and f'{res["summary"]["corrected_recorded"]} → {res["summary"]["corrected_replay"]}' in text
    assert len(page.find("img", section="h-layers")) == res["summary"]["newly_corrected"]
    assert (folder / "report.json").read_bytes() == before        # replay never rewrites the print's record
    assert clp(["replay", str(folder)]) == 0
    assert "no layer's decision changes" in capsys.readouterr().out


def test_a_change_the_recording_makes_is_marked(tmp_path, capsys):
    # The saved frame shows 3 holes, the print counted 2 and did not iron: replaying with the
    # print's own settings flips the decision, and that is blamed on the recording.
    d = make_report(tmp_path / "p", counts=[3, 4], threshold=3)
    rep = _recorded(d)
    lay = rep["layers"][0]
    lay.update(defects_before=2, corrected=False, would_correct=False, passes=0)
    lay["inspections"] = [lay["inspections"][0][:2]]
    (d / "report.json").write_text(json.dumps(rep))
    res = replay(d)
    first, second = res["layers"]
    assert first["change"] == "newly corrected" and first["from_recording"] and "recording" in first["note"]
    assert second["change"] == "same" and not second["from_recording"]
    assert res["summary"]["changes_from_recording"] == 1
    # A real settings change on the same layer is not blamed on the recording.
    res = replay(d, threshold=4)
    assert res["layers"][0]["change"] == "same"
    assert clp(["replay", str(d)]) == 0
    assert "newly corrected *" in capsys.readouterr().out


def test_replay_page_circles_what_the_new_settings_see(tmp_path):
    import cv2
    import numpy as np

    from clp_klipper.report import LOST, REPLAY, write_replay_html

    d = make_report(tmp_path / "p", counts=[2, 4], threshold=3)
    res = replay(d, threshold=2)                          # layer 1 becomes corrected: its photo is shown
    page = parse(write_replay_html(d, res))
    imgs = page.find("img", section="h-layers")
    assert [a["src"] for a in imgs] == ["replay/L001_raw.jpg"]
    thumb = cv2.imread(str(d / imgs[0]["src"]))

    def near(img, hex_colour, tol=40):
        bgr = np.array([int(hex_colour[i:i + 2], 16) for i in (5, 3, 1)])
        return np.all(np.abs(img.astype(int) - bgr) <= tol, axis=2)

    assert near(thumb, REPLAY).sum() >= 8 * 2 and not near(thumb, LOST, 10).any()
    # Stricter size limits: the same holes are now lost, circled teal.
    res = replay(d, threshold=2, detect={"min_defect_mm": 1.2})
    page = parse(write_replay_html(d, res))
    thumb = cv2.imread(str(d / page.find("img", section="h-layers")[0]["src"]))
    assert not near(thumb, REPLAY, 25).any() and near(thumb, LOST, 12).sum() >= 8


def test_malformed_records_make_layers_not_replayable_not_the_run_fail(tmp_path):
    d = make_report(tmp_path / "p", counts=[4, 1], threshold=3)
    rep = _recorded(d)
    rep["layers"] += [
        {"index": "x", "z": "abc", "frames": "L001_raw.jpg", "captures": {"frame": 1}, "pose": [1, "b"], "loops": [[1, 2]]},
        {"index": 9, "z": 0.2, "judged": True, "defects_before": 2, "frames": ["L001_raw.jpg"], "loops": "x",
         "captures": [{"frame": "L001_raw.jpg", "pass": 0, "pose": [125, 145, "z"], "roi": "all"}]},
        {"index": 10, "z": 0.2, "judged": True, "defects_before": 2, "frames": ["L001_raw.jpg"],
         "captures": [{"frame": "L001_raw.jpg", "pass": 0, "pose": [125, 145, 1.2], "roi": [1, 2]}]}]
    (d / "report.json").write_text(json.dumps(rep))
    res = replay(d, threshold=1)
    changes = [l["change"] for l in res["layers"]]
    assert changes[:2] == ["same", "newly corrected"] and changes[2:] == ["not replayable"] * 3


def test_the_correction_choice_is_replayed(folder):
    from clp_klipper.control.policy import Policy

    res = replay(folder)
    cor = [l for l in res["layers"] if (l.get("replay") or {}).get("corrected")]
    assert cor
    for l in cor:   # what the controller would choose on these frames, with its reason
        c = l["replay"]["correction"]
        assert c["mode"] in ("local", "whole") and c["why"] and c["reinspect"]
        assert "correction" in l["recorded"]
    res = replay(folder, policy=Policy.from_dict({"correction": "whole"}))
    cor = [l for l in res["layers"] if (l.get("replay") or {}).get("corrected")]
    assert cor and all(l["replay"]["correction"]["mode"] == "whole" for l in cor)
