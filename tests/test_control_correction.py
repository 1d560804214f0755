"""The correction choice in the closed loop, on the simulator (real bellows G-code, rendered
frames, the vision core's registration): `auto` irons locally while the registration error is
within what the margin allows, and the whole layer once the camera is off by more; every
choice is recorded on the layer with its reason, and the G-code stays safe."""
from __future__ import annotations

import pytest

from clp_klipper.control.policy import Policy
from clp_klipper.gcode.index import index_file
from clp_klipper.hosts.sim import simulate

LAYERS = list(range(10, 17))   # medium preset, seed 1: several layers over the threshold


@pytest.fixture(scope="module")
def bellow02(bundled_bellow):
    return index_file(bundled_bellow(0.2))


def _run(pf, offset=(0.0, 0.0), **pol):
    return simulate(pf, preset_name="medium", seed=1, mode="closed", layers=LAYERS, camera_offset_mm=offset,
                    policy=Policy.from_dict({"frames": "none", **pol}))


def _corrections(res):
    return [c for r in res["_objects"]["records"] for c in r.corrections]


def test_auto_local_when_registered_well(bellow02):
    res = _run(bellow02)
    cs = _corrections(res)
    assert cs and res["violations"] == 0
    assert all(c["policy"] == "auto" for c in cs)
    local = [c for c in cs if c["mode"] == "local"]
    assert local, [c["why"] for c in cs]
    for c in local:
        assert c["registration_mm"] is not None and c["registration_mm"] <= c["allowed_mm"]
        assert c["patches"] >= 1 and c["tour_mm"] <= c["input_tour_mm"] + 1e-6
        assert c["reinspect"] == "done" or c["reinspect"].startswith("skipped")
    skipped = [r for r in res["_objects"]["records"] if r.defects_after_predicted]
    for r in skipped:   # a skipped re-inspection: no frame after the pass, the count is the seal rule's
        assert r.defects_after == 0 and len(r.inspections) == 1


def test_auto_whole_when_the_camera_is_off(bellow02):
    res = _run(bellow02, offset=(0.0, 0.9))
    cs = _corrections(res)
    assert cs and res["violations"] == 0
    regs = [c["registration_mm"] for c in cs if c["registration_mm"] is not None]
    assert regs and min(regs) > 0.775          # the registration sees the slipped mount
    assert all(c["mode"] == "whole" and "registration error" in c["why"] for c in cs), [c["why"] for c in cs]


def test_whole_stays_the_papers_option(bellow02):
    res = _run(bellow02, correction="whole")
    cs = _corrections(res)
    assert cs and all(c["mode"] == "whole" and c["why"] == "correction: whole" for c in cs)
    assert all(c["reinspect"] == "done" for c in cs)
