"""The Z-shaped wipe: placement beside the part, and the stroke each layer prints."""
from __future__ import annotations

import math

import numpy as np
import pytest

from clp_klipper.control.ports import BedLimits
from clp_klipper.errors import ClpError
from clp_klipper.gcode.index import index_file
from clp_klipper.gcode.lineparse import parse_line
from clp_klipper.gcode.model import Layer, MachineState, PrintFile
from clp_klipper.gcode.wipe import (plan_wipe, union_bbox, wipe_line, wipe_params, wipe_stroke_from_params,
                                    wipe_stroke_gcode)
from test_gcode_iron_interp import Interp, extruded, non_print_e


def _gap(a, b) -> float:
    """Distance between two axis-aligned boxes (0 when they touch or overlap)."""
    dx = max(a[0] - b[2], b[0] - a[2], 0.0)
    dy = max(a[1] - b[3], b[1] - a[3], 0.0)
    return math.hypot(dx, dy)


def _wall_box(plan):
    h = plan.width / 2
    return (plan.x - h, plan.y - h, plan.x + plan.size + h, plan.y + plan.size + h)


def hand_file(bboxes, bed=(0.0, 0.0, 250.0, 210.0), heights=None) -> PrintFile:
    """A PrintFile with hand-built layers (only what the wipe reads: bbox, z, height)."""
    layers = []
    z = 0.0
    for k, bb in enumerate(bboxes, 1):
        h = heights[k - 1] if heights else 0.2
        z += h
        layers.append(Layer(k, round(z, 4), h, 1, 1, 0, 0, 10.0, bb, feedrates=(1200.0, 3000.0)))
    return PrintFile(None, b"", "test", "generic", "relative", layers, 0.0, 0, bed=bed, line_width=0.45)


@pytest.fixture(scope="module")
def bellow(bundled_bellow):
    return index_file(str(bundled_bellow(0.2)))


def test_plan_beside_upper_right_corner(bellow):
    plan = plan_wipe(bellow)
    u = union_bbox(bellow)
    assert plan.side == "right" and plan.size == 20.0
    wall = _wall_box(plan)
    assert _gap(wall, u) >= 5.0 - 1e-6                      # the clearance, from the wall's edge
    assert wall[0] > u[2] and wall[3] == pytest.approx(u[3] + plan.width / 2, abs=1e-3)   # right of the top corner
    bed = bellow.bed or (0, 0, 250, 210)
    assert bed[0] < wall[0] and wall[2] < bed[2] and bed[1] < wall[1] and wall[3] < bed[3]
    # Line width and E per mm from the file: width x height / filament cross-section.
    assert plan.width == pytest.approx(bellow.line_width or 0.45)
    area = math.pi * (bellow.filament_diameter / 2) ** 2
    assert plan.e_per_mm == pytest.approx(plan.width * 0.2 / area, rel=1e-6)


def test_plan_moves_to_a_free_side():
    # Part against the right edge of the bed: the wipe goes on top; against the top-right corner: to the left.
    pf = hand_file([(200.0, 50.0, 245.0, 100.0)])
    plan = plan_wipe(pf)
    assert plan.side == "top" and _gap(_wall_box(plan), (200, 50, 245, 100)) >= 5 - 1e-6
    pf = hand_file([(200.0, 170.0, 245.0, 205.0)])
    plan = plan_wipe(pf)
    assert plan.side == "left"
    for p in (plan_wipe(pf, size=10.0), plan_wipe(pf, clearance=12.0), plan_wipe(pf, bed=BedLimits(0, 0, 250, 210))):
        w = _wall_box(p)
        assert _gap(w, (200, 170, 245, 205)) >= p.clearance - 1e-6 and 0 < w[0] and w[2] < 250 and 0 < w[1] and w[3] < 210
    # The union of all layers counts, not just the first.
    pf = hand_file([(100, 100, 120, 120), (90, 95, 150, 125)])
    plan = plan_wipe(pf)
    assert _gap(_wall_box(plan), (90, 95, 150, 125)) >= 5 - 1e-6


def test_plan_refuses_when_no_room():
    pf = hand_file([(5.0, 5.0, 245.0, 205.0)])
    with pytest.raises(ClpError, match="no room"):
        plan_wipe(pf)
    with pytest.raises(ClpError):
        plan_wipe(hand_file([(100, 100, 110, 110)]), size=0.5)
    with pytest.raises(ClpError):
        plan_wipe(hand_file([(100, 100, 110, 110)]), clearance=-1)


def run_stroke(text, state: MachineState, z_before: float):
    it = Interp(state.x, state.y, z_before, state.e, state.f, state.absolute_xyz, state.absolute_e)
    return it.run(text)


@pytest.mark.parametrize("absolute_e", [False, True])
def test_stroke_extrudes_the_z_and_restores_modes(absolute_e):
    pf = hand_file([(100, 100, 130, 120)] * 3)
    plan = plan_wipe(pf)
    plan = type(plan)(**{**plan.__dict__, "retract": 0.8})
    st = MachineState(x=110.0, y=110.0, z=0.6, e=123.456 if absolute_e else 0.0, f=1800.0, absolute_e=absolute_e)
    text = wipe_stroke_gcode(plan, 3, 0.6, 0.2, st)
    it = run_stroke(text, st, 0.6)
    ex = [m for m in it.moves if m.kind == "extrude"]
    assert len(ex) == 3
    assert extruded(it.moves) == pytest.approx(plan.stroke_length * plan.width * 0.2 / plan.filament_area, rel=1e-3)
    assert abs(non_print_e(it.moves)) < 1e-9
    for m in ex:   # a Z drawn on the square at the layer's Z, at the plan's feedrate
        assert m.end[2] == pytest.approx(0.6) and m.f == pytest.approx(plan.f)
        for x, y in m.pts:
            assert plan.x - 1e-6 <= x <= plan.x + plan.size + 1e-6 and plan.y - 1e-6 <= y <= plan.y + plan.size + 1e-6
    assert math.dist(ex[1].start[:2], ex[1].end[:2]) == pytest.approx(plan.size * math.sqrt(2), rel=1e-6)
    assert min(m.end[2] for m in it.moves) == pytest.approx(0.6)   # never lower than the layer
    for m in it.moves:   # Z goes down only over the wipe square, never over the part
        if m.end[2] < m.start[2] - 1e-9:
            assert plan.x - 1e-6 <= m.end[0] <= plan.x + plan.size + 1e-6
            assert plan.y - 1e-6 <= m.end[1] <= plan.y + plan.size + 1e-6
    assert it.abs_e == absolute_e and it.abs_xyz and it.f == 1800.0
    if absolute_e:
        assert it.e == pytest.approx(123.456)


def test_strokes_alternate_and_grow_with_layers(bellow):
    plan = plan_wipe(bellow)
    ends = []
    tops = []
    for lay in bellow.layers[:6]:
        it = Interp(None, None, lay.z, 0.0, 1000.0, True, False).run(wipe_stroke_gcode(plan, lay.index, lay.z, lay.height))
        ex = [m for m in it.moves if m.kind == "extrude"]
        ends.append((ex[0].start[:2], ex[-1].end[:2]))
        tops.append(ex[0].end[2])
        assert extruded(it.moves) == pytest.approx(plan.stroke_length * plan.e_per_mm_at(lay.height), rel=1e-3)
    for (s0, e0), (s1, e1) in zip(ends, ends[1:]):
        assert np.allclose(e0, s1, atol=1e-3)          # each stroke starts where the previous one ended
    assert tops == sorted(tops) and tops[-1] > tops[0]  # the tower grows with the part


def test_stroke_is_driven_by_the_wipe_z_line_alone(bellow):
    """The macro and the hosts see only WIPE_Z's parameters: the stroke from them is identical."""
    plan = plan_wipe(bellow)
    lay = bellow.layer(7)
    line = wipe_line(wipe_params(plan, lay.index, lay.z, lay.height, lay.end_state))
    g = parse_line(line)
    assert g.command == "WIPE_Z"
    params = dict(g.words)
    for key in ("LAYER", "Z", "HEIGHT", "X", "Y", "SIZE", "WIDTH", "E_PER_MM", "F"):
        assert key in params
    assert wipe_stroke_from_params(params) == wipe_stroke_gcode(plan, lay.index, lay.z, lay.height, lay.end_state)
    with pytest.raises(ClpError, match="needs Z"):
        wipe_stroke_from_params({k: v for k, v in params.items() if k != "Z"})
    with pytest.raises(ClpError, match="not a number"):
        wipe_stroke_from_params({**params, "SIZE": "big"})
    with pytest.raises(ClpError):
        wipe_stroke_from_params({**params, "F": "0"})
