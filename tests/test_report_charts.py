"""The report's charts over degenerate ranges: one layer (a cancel in the first layer), equal values, zero, NaN, huge.

A report of one layer at Z 0.3 used to loop for ever in the tick maker (a step of ~1e-17
added to 0.3 never moves it); every case here must come back with a well-formed page.
"""
from __future__ import annotations

import json
import math

import pytest

from clp_klipper.report import write_report_html
from clp_klipper.report.charts import svg_defects_plot, svg_heatmap, svg_time_bar, ticks
from clp_klipper.report.reading import layer_rows

from report_fixture import parse

FIRST_LAYER_HEIGHTS = [0.05, 0.08, 0.1, 0.12, 0.15, 0.16, 0.2, 0.24, 0.25, 0.28, 0.3, 0.32, 0.35, 0.4, 0.45, 0.5,
                       0.6, 0.7, 0.75, 0.8, 1.0]


def _report(tmp_path, layers, summary=None):
    d = tmp_path / "print"
    d.mkdir(exist_ok=True)
    (d / "report.json").write_text(json.dumps({"file": "part.gcode", "settings": {"policy": {"threshold": 3}},
                                               "layers": layers, "summary": summary or {}, "finished": True}))
    return d


def _layer(i, z, before=0, after=None, corrected=False):
    lay = {"index": i, "z": z, "judged": True, "defects_before": before, "corrected": corrected,
           "durations_s": {"move": 1.0, "capture": 0.5}}
    if after is not None:
        lay["defects_after"] = after
    return lay


@pytest.mark.timeout(60)
@pytest.mark.parametrize("z", FIRST_LAYER_HEIGHTS)
def test_one_layer_at_every_first_layer_height(tmp_path, z):
    page = parse(write_report_html(_report(tmp_path, [_layer(1, z, before=4, after=1, corrected=True)])))
    assert not page.errors
    labels = [t for t in page.text if t.strip()]
    assert any(f"{z:g}" == t.strip() for t in labels), f"no Z tick {z:g}"


@pytest.mark.timeout(60)
@pytest.mark.parametrize("z", FIRST_LAYER_HEIGHTS)
def test_ticks_at_a_single_value(z):
    assert ticks(z, z) == [round(z, 10)]
    # the old failing call: half a default pitch either side, a span of float noise
    lo, hi = z - 0.5 + 0.5, z + 0.5 - 0.5
    t = ticks(lo, hi, 10)
    assert 1 <= len(t) <= 2 and all(abs(v - z) < 1e-9 for v in t)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("lo, hi, n", [
    (0.0, 0.0, 1), (0.0, 1e-300, None), (0.3, 0.3 + 1e-17, 1), (1e300, 1e300, 1), (-5.0, -5.0, 1),
    (0.0, 1.0, None), (0.2, 48.0, None), (0.0, 1e12, None), (0.0, 1e300, None), (-1e300, 1e300, None),
    (5.0, 1.0, None), (1e-12, 3e-12, None),
])
def test_ticks_are_short_finite_and_inside(lo, hi, n):
    t = ticks(lo, hi)
    if n is not None:
        assert len(t) == n
    assert 1 <= len(t) <= 61 and all(math.isfinite(v) for v in t)
    a, b = min(lo, hi), max(lo, hi)
    tol = max(abs(a), abs(b)) * 1e-9 + 1e-300
    assert all(a - tol <= v <= b + tol for v in t)
    assert t == sorted(t)


@pytest.mark.parametrize("lo, hi", [(math.nan, 1.0), (0.0, math.nan), (0.0, math.inf), (-math.inf, 0.0)])
def test_ticks_of_nan_or_infinite_ends_are_none(lo, hi):
    assert ticks(lo, hi) == []


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name, layers", [
    ("all equal Z", [_layer(i, 0.2, before=2) for i in range(1, 6)]),
    ("all equal defects", [_layer(i, 0.2 * i, before=5, after=5, corrected=True) for i in range(1, 6)]),
    ("zero defects", [_layer(i, 0.2 * i) for i in range(1, 6)]),
    ("zero Z", [_layer(1, 0.0, before=1)]),
    ("NaN and text", [{"index": 1, "z": "nan", "defects_before": "NaN"}, {"index": 2, "z": None, "defects_before": 3}]),
    ("huge Z", [_layer(1, 1e300, before=2), _layer(2, 1e300, before=1)]),
    ("huge counts", [_layer(1, 0.2, before=10**15), _layer(2, 0.4, before=1)]),
    ("huge spread", [_layer(1, 0.2, before=1), _layer(2, 1e12, before=2)]),
    ("no layers", []),
])
def test_degenerate_reports_render(tmp_path, name, layers):
    page = parse(write_report_html(_report(tmp_path, layers)))
    assert not page.errors and page.find("figure", id="defects-plot"), name


@pytest.mark.timeout(60)
def test_charts_directly_over_degenerate_input():
    rows = layer_rows({"layers": [_layer(1, 0.3, before=3)]})
    svg = svg_defects_plot(rows, threshold=3.0)
    assert svg.count("<svg") == 1 and ">0.3<" in svg
    assert "<svg" in svg_heatmap([], "none", [{"x_mm": 5.0, "y_mm": 5.0, "area_mm2": 0.1}], [])
    assert "<svg" in svg_heatmap([], "none", [{"x_mm": 1e12, "y_mm": -1e12, "area_mm2": 0.1}], [])
    assert "No step durations" in svg_time_bar({})
    assert "<svg" in svg_time_bar({"move": 1e300, "capture": 1.0})
