"""The Marlin benchmark's own checks (figures themselves come from `clp bench --only marlin`)."""
import sys

from clp_klipper.bench import marlin


def test_exactness_check_counts_lost_and_duplicated_lines():
    exp = ["G1 X1", "G1 X2", "G1 X3"]
    assert marlin._check(exp, ["M110 N1"] + exp) == (0, 0, True)
    assert marlin._check(exp, ["G1 X1", "G1 X3"]) == (1, 0, False)
    assert marlin._check(exp, ["G1 X1", "G1 X2", "G1 X2", "G1 X3"]) == (0, 1, False)
    assert marlin._check(exp, ["G1 X2", "G1 X1", "G1 X3"]) == (0, 0, False)      # reordered


def test_bench_lines_are_the_bellows_moves():
    lines = marlin._lines(200)
    assert len(lines) == 200 and all(c and ";" not in c for c in lines)
    assert not any(c.startswith(("M105", "M110", "M109", "M190")) for c in lines)


def test_missing_printrun_is_reported_not_fatal(monkeypatch):
    monkeypatch.setitem(sys.modules, "printrun", None)      # import printrun -> ImportError
    assert marlin._printcore(None, "unused", []) is None
