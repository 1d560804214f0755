"""The report page and replay on real simulator output (`clp simulate --report DIR`):
the bundled PrusaSlicer bellows, the simulated printer and camera, the real controller
and detection. Only a few layers, to stay quick."""
from __future__ import annotations

import json

import pytest

from clp_klipper.cli import main as clp
from clp_klipper.commands.replay import replay
from clp_klipper.report import AFTER, BEFORE

from report_fixture import parse



@pytest.fixture(scope="module")
def sim_report(bundled_bellow, tmp_path_factory):
    d = tmp_path_factory.mktemp("sim") / "print"
    src = bundled_bellow(0.3)
    assert clp(["simulate", str(src), "--preset", "poor", "--seed", "3", "--layers", "2-9", "--report", str(d), "--json"]) == 0
    return d


def test_simulated_print_report_page(sim_report, capsys):
    assert (sim_report / "report.html").is_file()      # the controller wrote it at the end
    assert clp(["report", str(sim_report)]) == 0
    rep = json.loads((sim_report / "report.json").read_text())
    page = parse(sim_report / "report.html")
    assert not page.errors
    judged = [l for l in rep["layers"] if l["judged"] and l["defects_before"]]
    assert len(page.find("rect", section="h-plot", fill=BEFORE, **{"class": "bar"})) == len(judged) > 0
    fixed = [l for l in rep["layers"] if l["corrected"] and l["defects_after"]]
    assert len(page.find("rect", section="h-plot", fill=AFTER, **{"class": "bar"})) == len(fixed)
    assert page.find("path", section="h-heat")         # the bellows' outline over the bed
    text = " ".join(" ".join(page.text).split())
    assert f'Layers corrected {rep["summary"]["corrected_layers"]} of {rep["summary"]["layers"]}' in text
    for l in rep["layers"]:     # each corrected layer says how it was ironed
        if l["corrected"]:
            assert l["corrections"] and f'corrected ×{l["passes"]} ({l["corrections"][0]["mode"]}' in text
    frames = {f for l in rep["layers"] for f in l["frames"] if not f.endswith("_full.jpg")}
    shown = {a["src"].split("/")[-1] for a in page.find("img", section="h-layers")}
    assert frames and frames <= shown
    # Defects were circled on the thumbnails of layers that had some.
    assert any(a["href"].startswith("annotated/") for a in page.find("a", section="h-layers"))


def test_simulated_print_replay(sim_report):
    base = replay(sim_report)
    s = base["summary"]
    assert s["replayed"] == s["layers"] == 8
    assert s["newly_corrected"] == s["no_longer_corrected"] == 0
    agree = [l for l in base["layers"] if l["baseline"]["defects"] == l["recorded"]["defects"]]
    # JPEG frames are close to the live ones: most layers' counts come out the same.
    assert len(agree) >= 0.75 * s["replayed"]
    low, high = replay(sim_report, threshold=1), replay(sim_report, threshold=20)
    assert high["summary"]["corrected_replay"] == 0
    assert high["summary"]["no_longer_corrected"] == s["corrected_recorded"]
    assert low["summary"]["corrected_replay"] >= s["corrected_recorded"]
    # Layers the print judged below its threshold but with a defect are corrected at threshold 1.
    want = {l["index"] for l in agree if 1 <= (l["recorded"]["defects"] or 0) < base["recorded_settings"]["threshold"]}
    got = {l["index"] for l in low["layers"] if l["change"] == "newly corrected"}
    assert want and want <= got
    assert low["summary"]["newly_corrected"] == len(got)


def test_replay_needs_the_gcode_when_outlines_are_not_recorded(sim_report, bundled_bellow, tmp_path, capsys):
    import shutil

    d = tmp_path / "moved"
    shutil.copytree(sim_report, d)
    rep = json.loads((d / "report.json").read_text())
    rep["gcode"] = str(tmp_path / "gone" / "bellow.gcode")
    rep["file"] = "bellow.gcode"
    (d / "report.json").write_text(json.dumps(rep))
    assert clp(["replay", str(d)]) == 1
    err = capsys.readouterr().err
    assert "--gcode" in err and len(err.strip().splitlines()) == 1
    assert clp(["replay", str(d), "--gcode", str(bundled_bellow(0.3)), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["summary"]["replayed"] == 8


def test_outline_from_the_gcode_when_not_recorded(sim_report, tmp_path):
    import shutil

    from clp_klipper.report import write_report_html

    d = tmp_path / "no-outline"
    shutil.copytree(sim_report, d)
    rep = json.loads((d / "report.json").read_text())
    rep.pop("outline", None)
    (d / "report.json").write_text(json.dumps(rep))
    page = parse(write_report_html(d))
    assert len(page.find("path", section="h-heat")) >= 2          # the bellows' walls, from the layer index
    assert "external perimeters from" in " ".join(page.text)
