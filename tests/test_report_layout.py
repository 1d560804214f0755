"""report.html's layout and the sections on how each layer was judged: the flagged layers first
and the rest folded; the outline registration and its drift; thin gaps by length x width apart
from round holes; the decision's tally; the normal look learned. Each with the keys the
controller writes (control/controller.py) and without them (older reports)."""
from __future__ import annotations

import json
import math

from clp_klipper.report import write_report_html
from clp_klipper.report.index import CAMERA, LEFT_IN_PART, render_index
from clp_klipper.report.sections import ranges

from report_fixture import Page, make_report, parse, with_vision_extras


def _text(page) -> str:
    return " ".join(" ".join(page.text).split())


def _write(d, rep):
    (d / "report.json").write_text(json.dumps(rep))
    return parse(write_report_html(d))


# ---------------------------------------------------------------- flagged first, the rest folded
def test_flagged_layers_first_the_rest_folded(tmp_path):
    counts = [0, 4, 1, 0, 2, 5, 0, 2, 3, 0]
    d = make_report(tmp_path / "p", counts=counts, threshold=3)   # layer 5: no verdict (camera failed)
    rep = json.loads((d / "report.json").read_text())
    rep["layers"][9]["skipped"] = "disabled"
    page = _write(d, rep)
    html = (d / "report.html").read_text()
    flagged_rows = [a["id"] for a in page.find("tr", section="h-layers") if a.get("class") == "flagged"]
    # Ironed (>= 3), and the layer without a verdict; nothing else.
    assert flagged_rows == ["layer-2", "layer-5", "layer-6", "layer-9"]
    ids = [a["id"] for a in page.find("tr", section="h-layers") if a.get("id")]
    assert sorted(ids, key=lambda s: int(s.split("-")[1])) == [f"layer-{i}" for i in range(1, 11)]   # each layer once
    # The flagged table comes before the fold, and the fold holds only the others, closed.
    start, fold = html.index('id="h-layers"'), html.index('<details id="other-layers">')
    for i in (2, 5, 6, 9):
        assert start < html.index(f'id="layer-{i}"') < fold
    for i in (1, 3, 4, 7, 8, 10):
        assert html.index(f'id="layer-{i}"') > fold
    det = page.find("details", section="h-layers", id="other-layers")[0]
    assert "open" not in det
    text = _text(page)
    assert "4 of 10 layer(s) flagged" in text
    assert "The other 6 layer(s) (2 with defects below the threshold, 1 skipped)" in text
    assert "The decision: a layer is ironed when its tally reaches 3" in text


def test_nothing_flagged(tmp_path):
    d = make_report(tmp_path / "p", counts=[0, 1, 2, 0], threshold=3)
    page = parse(write_report_html(d))
    text = _text(page)
    assert "No layer was flagged" in text and "The other 4 layer(s)" in text


# ---------------------------------------------------------------- the sections with the controller's keys
def test_sections_with_the_controllers_keys(tmp_path):
    d = make_report(tmp_path / "p", counts=[0, 4, 1, 0, 0, 5, 0, 0], threshold=3)
    rep = with_vision_extras(json.loads((d / "report.json").read_text()), gaps_on=(2,), poor_fit_on=(7,),
                             learned_from=(1, 4, 5))
    page = _write(d, rep)
    text = _text(page)
    # The tally: holes + gap weights = tally against the threshold, in the flagged row.
    assert "4 + 4 = 8 ≥ 3" in text
    # Thin gaps by length x width, apart from round holes, in their own section and the layer's row.
    gap_rows = page.find("tr", section="h-gaps")
    assert len(gap_rows) == 1 + 2           # header + the two gaps
    assert "4.92 × 0.51 mm" in text and "1.99 × 0.47 mm" in text
    assert "2 thin gap(s) along the lines on 1 layer(s), 6.9 mm in all, the longest 4.9 mm" in text
    holes = sum(l["inspections"][0]["holes"] for l in rep["layers"] if l["inspections"])
    assert f"and {holes} round hole(s), counted apart" in text
    assert "2 (4.9 × 0.51, 2.0 × 0.47 mm)" in text        # the layer table's gap cell
    # The heatmap draws each gap as a stroke of its length; holes stay cells.
    strokes = page.find("line", section="h-heat", **{"class": "gap"})
    assert len(strokes) == 2
    s0 = strokes[0]
    assert math.hypot(float(s0["x2"]) - float(s0["x1"]), float(s0["y2"]) - float(s0["y1"])) > 20
    # Registration: per layer, the chart, steady, the poor fit said.
    assert "dx +0.02 dy -0.05 mm +0.10° ×1.002" in text
    assert page.find("polyline", section="h-reg", **{"class": "drift"})
    assert "steady" in text and "1 poor fit(s)" in text and "poor fit" in text
    assert not page.find("p", section="h-reg", id="drift-warning")
    # The normal look: from which layers, the cut-off, the layers judged with it.
    assert "3 clean layer(s): 1, 4–5" in text
    assert "0.875 of the normal look" in text
    assert "a pixel darker than 0.700 of its local normal look" in text
    assert "judged with it 3 layer(s): 6–8" in text


def test_a_slipping_camera_mount_is_flagged(tmp_path):
    d = make_report(tmp_path / "p", counts=[0, 1, 0, 2, 0, 0, 1, 0], threshold=3)
    rep = with_vision_extras(json.loads((d / "report.json").read_text()), drift_mm_per_layer=0.06)
    page = _write(d, rep)
    warn = page.find("p", section="h-reg", id="drift-warning")
    assert warn
    text = _text(page)
    assert "drifted 0.42 mm from the first layer's (furthest at layer 8)" in text
    # The chart's X line climbs: its last point sits above its first (SVG y grows down).
    line = page.find("polyline", section="h-reg", **{"class": "drift"})[0]["points"].split()
    assert float(line[-1].split(",")[1]) < float(line[0].split(",")[1])


def test_sections_without_the_keys(tmp_path):
    """An older report (no registration, gaps, tally or normal look): the page says so."""
    d = make_report(tmp_path / "p", counts=[0, 4, 1], threshold=3)
    page = parse(write_report_html(d))
    text = _text(page)
    assert not page.errors
    assert "No outline registration was recorded" in text
    assert "No thin gaps were recorded" in text
    assert "No normal look was recorded" in text
    cols = (d / "report.html").read_text()
    assert ">Registration</th>" not in cols and ">Thin gaps (length × width)</th>" not in cols


def test_looked_for_gaps_and_found_none(tmp_path):
    d = make_report(tmp_path / "p", counts=[0, 4, 1], threshold=3)
    rep = with_vision_extras(json.loads((d / "report.json").read_text()))
    text = _text(_write(d, rep))
    assert "No thin gap was found; 5 round hole(s)" in text
    # Per-layer looks recorded, nothing learned in the summary: said as not learned.
    assert "Not learned: 0 clean layer(s) seen" in text


def test_odd_values_in_the_new_keys_never_crash(tmp_path):
    d = make_report(tmp_path / "p", counts=[4, 1, 0], threshold=3)
    rep = with_vision_extras(json.loads((d / "report.json").read_text()), gaps_on=(1,))
    ins = rep["layers"][0]["inspections"][0]
    ins["registration"] = {"dx_mm": "NaN", "dy_mm": None, "fit": "x", "ok": False, "note": "<b>bad</b>"}
    ins["gaps"] = [{"length_mm": "long"}, "junk", {"length_mm": 3.0, "width_mm": 0.4, "x_mm": None, "weight": "w"}]
    ins["holes"] = "many"
    ins["normal_look"] = "dark"
    rep["layers"][1]["inspections"][0]["registration"] = [1, 2]
    rep["summary"]["registration"] = {"drift_mm": "far", "layers": None}
    rep["summary"]["normal_look"] = {"ready": True, "tail": "x", "from_layers": ["a", 2]}
    page = _write(d, rep)
    assert not page.errors and not page.find("b")
    text = _text(page)
    assert "3.00 × 0.40 mm" in text


def test_simulated_truth_named_apart_from_the_camera(tmp_path):
    d = make_report(tmp_path / "p", counts=[4, 1, 0], threshold=3)
    rep = json.loads((d / "report.json").read_text())
    rep["simulation"] = {"defects_injected": 9, "defects_left_in_part": 2, "open_loop_defects_left_in_part": 9}
    text = _text(_write(d, rep))
    assert "Defects still seen" in text and "found at first inspection (camera tallies)" in text
    assert "Defects left in the part 2 of the 9 the simulation made, 9 left with the loop off (simulated truth)" in text
    del rep["simulation"]
    assert "Defects left in the part" not in _text(_write(d, rep))


def test_the_page_reflows_on_a_phone(tmp_path):
    """The rules the narrow layout rests on (the browser test screenshots it)."""
    d = make_report(tmp_path / "p", counts=[4, 1], threshold=3)
    html = write_report_html(d).read_text()
    assert '<meta name="viewport" content="width=device-width, initial-scale=1">' in html
    assert "@media (max-width:640px)" in html and 'class="cards-narrow layers"' in html
    page = parse(d / "report.html")
    cells = [a for t, a, s in page.elements if s == "h-layers" and t in ("td", "th") and a.get("scope") != "col"]
    assert cells and all(a.get("data-label") for a in cells)   # each cell keeps its label as a card


def test_ranges():
    assert ranges([1, 2, 3, 7, 9, 10]) == "1–3, 7, 9–10"
    assert ranges([]) == "" and ranges([5]) == "5"


# ---------------------------------------------------------------- the demo's index
def test_demo_index_links_and_names_both_measures():
    table = {"good": {"layers": 240, "defects_open": 148, "defects_closed": 50, "defects_reduction_pct": 66.2,
                      "camera_found": 139, "camera_still_seen": 47, "corrected_layers_pct": 9.2, "time_added_pct": 19.8,
                      "inspection_s_per_layer": 1.44, "report": "/abs/good"},
             "poor": {"layers": 80, "defects_open": 320, "defects_closed": 70, "defects_reduction_pct": 78.1,
                      "camera_found": 285, "camera_still_seen": 75, "corrected_layers_pct": 56.2, "time_added_pct": 152.0,
                      "inspection_s_per_layer": None, "report": "/abs/poor"}}
    html = render_index(table, title="demo <x>")
    p = Page()
    p.feed(html)
    p.close()
    assert not p.errors
    hrefs = [a["href"] for a in p.find("a")]
    assert {"good/report.html", "poor/report.html", "good/report.json"} <= set(hrefs)
    assert all(not h.startswith(("/", "http")) for h in hrefs)      # relative: served under any prefix
    text = " ".join(" ".join(p.text).split())
    assert "320 → 70 (−78.1 %)" in text and "285 → 75" in text
    assert LEFT_IN_PART in text and CAMERA in text
    assert "demo <x>" in text and "<x>" not in html.replace("&lt;x&gt;", "")
    assert not p.find("script")


def test_many_gaps_the_longest_shown_all_folded(tmp_path):
    d = make_report(tmp_path / "p", counts=[1] * 8, threshold=3)
    rep = with_vision_extras(json.loads((d / "report.json").read_text()), gaps_on=tuple(range(1, 9)))
    page = _write(d, rep)
    assert "The 8 longest:" in _text(page)
    folded = page.find("details", section="h-gaps", id="all-gaps")
    assert folded and "open" not in folded[0]
    assert len(page.find("tr", section="h-gaps")) == (1 + 8) + (1 + 14)   # layer 5 had no verdict: 7 layers x 2 gaps


def test_layers_refused_for_a_poor_registration_are_said(tmp_path):
    d = make_report(tmp_path / "p", counts=[1, 0, 2, 0], threshold=3)
    rep = with_vision_extras(json.loads((d / "report.json").read_text()))
    rep["layers"][2].update(judged=False, defects_before=None, defects_after=None, inspections=[],
                            error="detection could not judge the frame: outline not registered: the outline does not "
                                  "fit the photo's edges (fit 1.10 < 1.25); misregistration is not counted as defects")
    page = _write(d, rep)
    assert page.find("p", section="h-reg", id="not-registered")
    assert "1 layer(s) not judged because the outline did not fit the photo (layers 3)" in _text(page)
    assert "layer-3" in [a["id"] for a in page.find("tr", section="h-layers") if a.get("class") == "flagged"]


def test_a_demo_report_links_back_to_the_index(tmp_path):
    d = make_report(tmp_path / "run" / "poor", counts=[1], threshold=3)
    assert "../index.html" not in write_report_html(d).read_text()
    (tmp_path / "run" / "index.html").write_text("<!DOCTYPE html>")
    assert 'href="../index.html"' in write_report_html(d).read_text()
