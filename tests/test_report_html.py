"""report.html from a report folder: structure checked with an HTML parser; `clp report`."""
from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import pytest

from clp_klipper.cli import main as clp
from clp_klipper.report import AFTER, BEFORE, load_report, pass_defects, write_report_html
from clp_klipper.errors import ClpError

from report_fixture import make_report, parse


@pytest.fixture
def report_dir(tmp_path):
    return make_report(tmp_path / "print")


def test_page_structure(report_dir):
    out = write_report_html(report_dir)
    assert out == report_dir / "report.html"
    page = parse(out)
    assert not page.errors, page.errors
    assert not page.stack or [t for t, _ in page.stack] == [], f"unclosed: {page.stack}"
    for sec in ("h-summary", "h-plot", "h-heat", "h-time", "h-layers", "h-settings"):
        assert page.find("section", **{"aria-labelledby": sec}), sec
        assert page.find("h2", id=sec)
    html_attrs = page.find("html")[0]
    assert html_attrs.get("lang") == "en"
    # Every chart is inline SVG with an accessible title.
    svgs = [a for t, a, _ in page.elements if t == "svg"]
    assert len(svgs) >= 3 and all(a.get("role") == "img" and a.get("aria-labelledby") for a in svgs)


def test_summary_figures(report_dir):
    rep = json.loads((report_dir / "report.json").read_text())
    page = parse(write_report_html(report_dir))
    text = " ".join(" ".join(page.text).split())
    s = rep["summary"]
    assert f'Layers corrected {s["corrected_layers"]} of {s["layers"]}' in text
    assert f'Defects still seen {s["defects_remaining"]} after correction' in text
    assert f'+{s["time_overhead_pct"]:.1f} %' in text


def test_plot_bars_match_the_layers(report_dir):
    rep = json.loads((report_dir / "report.json").read_text())
    page = parse(write_report_html(report_dir))
    bars = page.find("rect", section="h-plot", fill=BEFORE, **{"class": "bar"})
    after = page.find("rect", section="h-plot", fill=AFTER, **{"class": "bar"})
    want_before = [l for l in rep["layers"] if l["judged"] and l["defects_before"]]
    want_after = [l for l in rep["layers"] if l["corrected"] and l["defects_after"]]
    assert len(bars) == len(want_before) > 0
    assert len(after) == len(want_after) > 0
    # Taller bar for more defects: heights are proportional to the counts.
    hs = [float(b["height"]) for b in bars]
    counts = [l["defects_before"] for l in want_before]
    ratio = [h / c for h, c in zip(hs, counts)]
    assert max(ratio) - min(ratio) < 1e-3 * max(ratio)
    # Every ironed layer is marked under the axis (also one with nothing left), the not-judged one in grey.
    ironed = page.find("rect", section="h-plot", **{"class": "ironed"})
    assert len(ironed) == sum(1 for l in rep["layers"] if l["corrected"]) > len(want_after) - 1
    assert len(page.find("rect", section="h-plot", **{"class": "nj"})) == sum(1 for l in rep["layers"] if not l["judged"]) == 1


def test_heatmap_over_outline(report_dir):
    rep = json.loads((report_dir / "report.json").read_text())
    page = parse(write_report_html(report_dir))
    paths = page.find("path", section="h-heat")
    assert len(paths) == 2            # the ring's outside and its chamber
    cells = [a for a in page.find("rect", section="h-heat") if a.get("fill", "").startswith("#f") or a.get("fill", "").startswith("#e") or a.get("fill", "").startswith("#a")]
    assert cells
    left = sum(len(l["inspections"][-1]) for l in rep["layers"] if l["judged"])
    assert len(page.find("circle", section="h-heat")) == left


def test_outline_falls_back_to_bbox_then_nothing(tmp_path):
    d = make_report(tmp_path / "noloops", loops=False)
    rep = json.loads((d / "report.json").read_text())
    for l in rep["layers"]:
        l["bbox"] = [115.0, 95.0, 135.0, 115.0]
    (d / "report.json").write_text(json.dumps(rep))
    page = parse(write_report_html(d))
    assert len(page.find("path", section="h-heat")) == 1
    assert "bounding box" in " ".join(page.text)
    for l in rep["layers"]:
        del l["bbox"]
    (d / "report.json").write_text(json.dumps(rep))
    page = parse(write_report_html(d))
    assert not page.find("path", section="h-heat")
    assert page.find("circle", section="h-heat")    # the defects are still placed


def test_thumbnails_are_files_linking_to_full_frames(report_dir):
    rep = json.loads((report_dir / "report.json").read_text())
    page = parse(write_report_html(report_dir))
    imgs = page.find("img", section="h-layers")
    frames = {f for l in rep["layers"] for f in l["frames"]}
    assert frames and {Path(a["src"]).name for a in imgs} >= frames
    for a in imgs:
        assert a.get("alt", "").startswith("Layer ")
        thumb = report_dir / a["src"]
        assert thumb.is_file() and a["src"].startswith("thumbs/")
        im = cv2.imread(str(thumb))
        assert im is not None and im.shape[1] <= 240
    links = {a["href"] for a in page.find("a", section="h-layers")}
    assert frames <= links and all((report_dir / h).is_file() for h in links)


def test_self_contained_no_network_no_script(report_dir):
    text = write_report_html(report_dir).read_text()
    page = parse(report_dir / "report.html")
    assert not page.find("script") and not page.find("link")
    for tag, a, _ in page.elements:
        for k in ("src", "href"):
            v = a.get(k)
            if v:
                assert not re.match(r"^[a-z]+:", v), f"{tag} {k}={v} leaves the folder"
    assert "http://" not in text.replace('xmlns="http://www.w3.org/2000/svg"', "")
    assert "https://" not in text


def test_untrusted_text_is_escaped(tmp_path):
    d = make_report(tmp_path / "x", n_layers=3)
    rep = json.loads((d / "report.json").read_text())
    rep["file"] = '<script>alert(1)<\\script>.gcode'
    rep["layers"][0]["error"] = '"><img src=x onerror=alert(1)>'
    rep["settings"]["note"] = "<b>bold</b>"
    (d / "report.json").write_text(json.dumps(rep))
    page = parse(write_report_html(d))
    assert not page.find("script") and not page.find("b")
    assert not [a for t, a, _ in page.elements if any(k.startswith("on") for k in a)]
    assert "<script>alert(1)<\\script>.gcode" in " ".join(page.text)


def test_missing_fields_and_missing_frames_are_tolerated(tmp_path):
    d = tmp_path / "sparse"
    d.mkdir()
    (d / "report.json").write_text(json.dumps({"layers": [
        {"index": 1, "z": 0.2},
        {"index": 2, "z": 0.4, "judged": True, "defects_before": 4, "corrected": True, "passes": 1,
         "defects_after": 1, "frames": ["L002_raw.jpg"], "durations_s": {"correct": 3.0, "weird": 1.0}},
        {"index": 3, "skipped": "disabled"}, "not a layer"]}))
    page = parse(write_report_html(d))
    text = " ".join(page.text)
    assert "frame missing" in text and "skipped: disabled" in text
    assert not page.errors


def test_empty_report(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    (d / "report.json").write_text('{"file": "a.gcode", "layers": []}')
    page = parse(write_report_html(d))
    assert "No layer was flagged" in " ".join(page.text)


def test_controller_record_format_for_pass_defects():
    lay = {"defects": [{"pass": 1, "count": 1, "defects": [{"x_mm": 1, "y_mm": 2, "area_mm2": 0.3}]},
                       {"pass": 0, "count": 2, "defects": [{"x_mm": 1, "y_mm": 2}, {"x_mm": 3, "y_mm": 4}]}]}
    p = pass_defects(lay)
    assert [len(x) for x in p] == [2, 1]
    flat = {"defects": [{"x_mm": 1, "y_mm": 2, "pass": 0}, {"x_mm": 5, "y_mm": 6, "pass": 1}]}
    assert [len(x) for x in pass_defects(flat)] == [1, 1]


@pytest.mark.parametrize("content, msg", [(None, "no report.json"), ("{not json", "not valid JSON"),
                                          ('[1, 2]', "expected an object")])
def test_bad_folder_is_one_clear_error(tmp_path, content, msg):
    d = tmp_path / "bad"
    d.mkdir()
    if content is not None:
        (d / "report.json").write_text(content)
    with pytest.raises(ClpError, match=msg):
        load_report(d)


def test_clp_report_command(report_dir, tmp_path, capsys):
    assert clp(["report", str(report_dir)]) == 0
    assert capsys.readouterr().out.strip().endswith("report.html")
    assert (report_dir / "report.html").stat().st_size > 5000
    before = (report_dir / "report.json").read_bytes()
    (tmp_path / "none").mkdir()
    assert clp(["report", str(tmp_path / "none")]) == 1
    err = capsys.readouterr().err
    assert "has no report.json" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert (report_dir / "report.json").read_bytes() == before    # the report itself is never touched


def _near(img, hex_colour, tol=40):
    import numpy as np
    bgr = np.array([int(hex_colour[i:i + 2], 16) for i in (5, 3, 1)])
    return np.all(np.abs(img.astype(int) - bgr) <= tol, axis=2)


def test_thumbnails_circle_the_recorded_defects(tmp_path):
    import numpy as np
    from report_fixture import capture_pose, fixture_camera, roi_of

    d = make_report(tmp_path / "p", counts=[0, 3, 1], threshold=3)
    rep = json.loads((d / "report.json").read_text())
    page = parse(write_report_html(d))
    clean = cv2.imread(str(d / "thumbs" / "L001_raw.jpg"))
    assert not _near(clean, BEFORE).any()                        # nothing to circle on a clean layer
    cam, lay = fixture_camera(), rep["layers"][1]
    thumb = cv2.imread(str(d / "thumbs" / "L002_raw.jpg"))
    ring = _near(thumb, BEFORE)
    x0, y0, _, _ = roi_of(cam, lay["z"])
    scale = thumb.shape[1] / cv2.imread(str(d / "L002_raw.jpg")).shape[1]
    for defect in lay["inspections"][0]:                        # an orange ring around every recorded defect
        u, v = cam.project_xy(np.array([[defect["x_mm"], defect["y_mm"]]]), lay["z"], capture_pose(lay["z"]))[0]
        cx, cy = int((u - x0) * scale), int((v - y0) * scale)
        assert ring[max(0, cy - 14):cy + 15, max(0, cx - 14):cx + 15].sum() >= 8
    after = cv2.imread(str(d / "thumbs" / "L002_p1.jpg"))
    assert _near(after, AFTER).sum() >= 8 * len(lay["inspections"][1]) and not _near(after, BEFORE).any()
    # The thumbnail opens the annotated full-size frame; the original stays linked.
    hrefs = {a["href"] for a in page.find("a", section="h-layers")}
    assert "annotated/L002_raw.jpg" in hrefs and "L002_raw.jpg" in hrefs and (d / "annotated" / "L002_raw.jpg").is_file()
    # Without a calibration the thumbnails are plain (and the page still builds).
    (d / "camera.yaml").unlink()
    rep["settings"].pop("calibration")
    (d / "report.json").write_text(json.dumps(rep))
    page = parse(write_report_html(d))
    assert not _near(cv2.imread(str(d / "thumbs" / "L002_raw.jpg")), BEFORE).any()
    assert "L002_raw.jpg" in {a["href"] for a in page.find("a", section="h-layers")}


def test_unfinished_print_and_shadow_are_said(tmp_path):
    d = make_report(tmp_path / "p", counts=[4, 0], threshold=3)
    rep = json.loads((d / "report.json").read_text())
    rep["finished"] = None
    rep["settings"]["shadow"] = True
    (d / "report.json").write_text(json.dumps(rep))
    for l in rep["layers"]:          # a shadow print: nothing ironed, the decision recorded
        l.update(would_correct=l["corrected"], corrected=False, passes=0, escalated=False)
    (d / "report.json").write_text(json.dumps(rep))
    page = parse(write_report_html(d))
    text = " ".join(" ".join(page.text).split())
    assert "has not finished" in text and "shadow: inspected only" in text
    assert "over threshold, not ironed" in text and not page.find("rect", section="h-plot", **{"class": "ironed"})
    rep["finished"] = "2026-12-13T06:00:00+00:00"
    (d / "report.json").write_text(json.dumps(rep))
    assert "has not finished" not in " ".join(parse(write_report_html(d)).text)


def test_clp_report_on_a_folder_of_report_folders(tmp_path, capsys):
    """What `clp demo --report DIR` leaves: one report folder per print."""
    for name in ("good", "poor"):
        make_report(tmp_path / "demo" / name, n_layers=3)
    assert clp(["report", str(tmp_path / "demo")]) == 0
    out = capsys.readouterr().out.split()
    assert [Path(p).parent.name for p in out] == ["good", "poor"]
    assert all(Path(p).is_file() for p in out)
    assert clp(["replay", str(tmp_path / "demo")]) == 1
    err = capsys.readouterr().err
    assert "good, poor" in err and len(err.strip().splitlines()) == 1


def test_malformed_values_never_crash_the_page(tmp_path):
    d = make_report(tmp_path / "p", counts=[4, 1, 0], threshold=3)
    rep = json.loads((d / "report.json").read_text())
    bad = [{"index": "x", "z": "abc", "frames": "L001_raw.jpg", "durations_s": [1, 2], "inspections": {"a": 1},
            "captures": {"frame": 1}, "pose": [1, "b"], "defects_before": "many", "loops": [[1, 2]]},
           {"index": 9, "z": None, "inspections": [{"pass": "p", "defects": [{"x_mm": "1"}, "junk", None]}],
            "captures": [{"frame": "L001_raw.jpg", "pass": 0, "pose": [125, 145, "z"], "roi": "all"}],
            "frames": ["../../etc/passwd", None, 3], "defects_before": 2, "judged": True}]
    rep["layers"] += bad
    rep["summary"] = {"layers": "n", "time_overhead_pct": "NaN"}
    rep["settings"]["calibration"] = 42
    rep["outline"] = "none"
    (d / "report.json").write_text(json.dumps(rep))
    page = parse(write_report_html(d))
    assert not page.errors and "frame missing" in " ".join(page.text)
    # The link never leaves the folder.
    assert all(".." not in a.get("href", "") for a in page.find("a"))
