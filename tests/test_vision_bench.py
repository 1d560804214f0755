"""The benchmark's scoring rule: a detection matches a true defect within max(1 mm, 0.6 x its length)."""
from __future__ import annotations

from types import SimpleNamespace as D

from clp_klipper.bench.vision import Tally, match


def _t(x, y, size):
    return {"x_mm": x, "y_mm": y, "size_mm": size}


def test_match_radius_and_one_to_one():
    truth = [_t(10, 10, 0.4), _t(30, 10, 5.0)]
    found = [D(x_mm=10.9, y_mm=10), D(x_mm=32.9, y_mm=10), D(x_mm=10.2, y_mm=10), D(x_mm=50, y_mm=50)]
    tp, fp, fn, errs = match(found, truth)
    assert (tp, fp, fn) == (2, 2, 0)                  # 10.2 takes the small defect (closest first); 32.9 is within 3 mm
    assert sorted(round(e, 3) for e in errs) == [0.2, 2.9]
    tp, fp, fn, _ = match([D(x_mm=11.1, y_mm=10)], [_t(10, 10, 0.4)])
    assert (tp, fp, fn) == (0, 1, 1)                  # beyond the 1 mm floor


def test_tally_counts_voids_apart_and_unjudged_as_missed():
    t = Tally()
    det = D(judged=True, defects=[D(x_mm=10, y_mm=10), D(x_mm=20, y_mm=20)])
    t.add(det, [_t(10, 10, 1.0)], voids=[{"x_mm": 20.1, "y_mm": 20, "size_mm": 0.2}])
    assert (t.tp, t.fp, t.fn, t.voids) == (1, 0, 0, 1)
    t.add(D(judged=False, defects=[]), [_t(1, 1, 1.0), _t(5, 5, 1.0)])
    assert t.fn == 2 and t.unjudged == 1
    assert t.recall == 1 / 3 and t.precision == 1.0
