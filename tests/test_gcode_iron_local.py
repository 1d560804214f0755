"""Local ironing's plan (gcode/localplan.py) and the correction choice (control/correction.py).

The plan: a short tour between patches, hops only where a travel crosses a wall, nearly touching
patches merged. The pass is run through the independent interpreter on the bundled PrusaSlicer
bellows: every retraction balanced, Z never below the layer nor lowered while moving, inside the
bed, and the machine left as the layer left it.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from clp_klipper.control import correction
from clp_klipper.control.policy import Policy
from clp_klipper.gcode import localplan
from clp_klipper.gcode.index import index_file
from clp_klipper.gcode.iron import iron_pass
from conftest import CORPUS_FILES
from test_gcode_iron import layer_states
from test_gcode_iron_interp import non_print_e


def _len(order, cents, start, end):
    pts = [start] + [cents[k] for k in order] + [end]
    return sum(math.dist(a, b) for a, b in zip(pts, pts[1:]))


def test_tour_is_shorter_than_the_input_order():
    cents = [(0.0, 0.0), (30.0, 0.0), (10.0, 0.0), (40.0, 0.0), (20.0, 0.0)]
    start, end = (-5.0, 0.0), (45.0, 0.0)
    order = localplan.tour(cents, start, end)
    assert sorted(order) == list(range(5))
    assert _len(order, cents, start, end) == pytest.approx(50.0)
    assert _len(list(range(5)), cents, start, end) > 100.0


def test_two_opt_beats_nearest_neighbour():
    # nearest neighbour from the start walks right along the bottom, then has to come back:
    # 2-opt finds the loop that ends at `end` next to the start.
    cents = [(1.0, 0.0), (2.0, 0.0), (3.0, 0.0), (3.0, 2.0), (2.0, 2.0), (1.0, 2.0), (0.0, 2.0)]
    start, end = (0.0, 0.0), (0.0, 2.5)
    order = localplan.tour(cents, start, end)
    rng = np.random.default_rng(3)
    for _ in range(20):   # no random order is shorter
        perm = list(rng.permutation(len(cents)))
        assert _len(order, cents, start, end) <= _len(perm, cents, start, end) + 1e-9
    assert _len(order, cents, start, end) == pytest.approx(1 + 1 + 1 + 2 + 1 + 1 + 1 + 0.5)


def test_crossing_a_wall():
    square = [np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)]
    hole = [np.array([[4, 4], [6, 4], [6, 6], [4, 6]], float)]
    edges = localplan.wall_edges(square + hole)
    assert not localplan.crosses_wall((1, 1), (9, 2), edges)          # inside, clear of the hole
    assert localplan.crosses_wall((5, 1), (5, 9), edges)              # across the hole
    assert localplan.crosses_wall((5, 5), (15, 5), edges)             # from the hole out of the part
    assert localplan.crosses_wall((8, 8), (12, 8), edges)             # out of the part
    assert not localplan.crosses_wall((0, 5), (3, 5), edges)          # from a point on the wall, inwards
    assert not localplan.crosses_wall((0, 2), (0, 8), edges)          # along the wall


def test_patches_merge_when_nearly_touching():
    m = 3.0
    pts = [(0.0, 0.0), (6.8, 0.0), (20.0, 0.0), (27.5, 0.0)]
    groups = sorted(sorted(g) for g in localplan.patches_of(pts, m, 1.0))
    assert groups == [[0, 1], [2], [3]]            # 0.8 mm apart: merged; 1.5 mm apart: not
    groups = sorted(sorted(g) for g in localplan.patches_of(pts, m, 2.0))
    assert groups == [[0, 1], [2, 3]]
    assert len(localplan.patches_of(pts, m, 0.0)) == 4


@pytest.fixture(scope="module")
def bellow02(bundled_bellow):
    return index_file(bundled_bellow(0.2))


def _outline_points(lay, n):
    pts = max((lp.points for lp in lay.loops), key=len)
    k = np.linspace(0, len(pts) - 1, n, endpoint=False).astype(int)
    return [(float(pts[i, 0]), float(pts[i, 1])) for i in k]


def _bed(pf):
    return (0.0, 0.0, 250.0, 210.0) if pf.bed is None else pf.bed


def test_local_pass_plan_and_safety(bellow02):
    pf, n = bellow02, 20
    lay = pf.layer(n)
    pts = _outline_points(lay, 8)
    pts = [pts[k] for k in (0, 4, 2, 6, 1, 5, 3, 7)]    # a scattered order: the plan must not follow it
    res = iron_pass(pf, n, points=pts, margin=1.5, merge_mm=0.5, bed=_bed(pf), start_xy=(lay.bbox[0] - 40, lay.bbox[1]))
    assert res.local and res.moves > 0
    assert res.tour_mm < res.input_tour_mm
    assert sorted(i for p in res.patches for i in p) == list(range(8))
    assert all(c <= 0.3 for c in res.clearance_mm)      # every point lies on the outline: an ironed line over it
    after, _ = layer_states(pf, n)[1][n - 1]
    it = after.copy().run(res.gcode)
    edges = localplan.wall_edges([lp.points for lp in lay.loops])
    lifted = 0
    for k, m in enumerate(it.moves):
        assert m.end[2] >= lay.z - 1e-9                       # never below the layer
        if m.end[2] < m.start[2] - 1e-9:
            assert m.end[:2] == m.start[:2]                    # lowering only straight down
        x0, y0, x1, y1 = _bed(pf)[:4]
        assert x0 <= m.end[0] <= x1 and y0 <= m.end[1] <= y1
        if m.kind != "travel" or m.end[:2] == m.start[:2] or None in m.start:
            continue
        crosses = localplan.crosses_wall(m.start[:2], m.end[:2], edges)
        if m.end[2] > lay.z + 0.5:
            lifted += 1
            assert crosses or k < 3, f"a lifted travel that crosses no wall: {m.line}"   # the first: from an unknown start
        else:
            assert not crosses, f"a travel at layer Z across a wall: {m.line}"
    assert lifted == res.hops
    assert res.travels > 0                                  # some travels stay at layer Z
    assert abs(non_print_e(it.moves)) < 1e-4                # retractions balanced
    assert it.state() == after.state()                      # modes, E, feedrate, position restored


def test_local_pass_merged_patch(bellow02):
    lay = bellow02.layer(20)
    a = _outline_points(lay, 40)[0]
    b = (a[0] + 0.8, a[1])
    res = iron_pass(bellow02, 20, points=[a, b], margin=2.0, merge_mm=1.0, bed=_bed(bellow02))
    assert res.patches == [[0, 1]] or res.patches == [[1, 0]]


# ------------------------------------------------------------------ the choice

def _pol(**kw):
    return Policy.from_dict(kw)


def _hole(x, y, area=0.3):
    return {"x_mm": x, "y_mm": y, "area_mm2": area}


def test_auto_choice_follows_the_registration_error():
    defects = [_hole(10, 10), _hole(12, 10), _hole(20, 15)]
    small = {"ok": True, "shift_mm": 0.3, "deg": 0.0, "scale": 1.0}
    large = {"ok": True, "shift_mm": 1.4, "deg": 0.0, "scale": 1.0}
    pol = _pol(local_margin_mm=1.5)
    c = correction.precheck(pol, defects, small, (15, 12), 0.45)
    assert c["mode"] == "local" and c["registration_mm"] == pytest.approx(0.3)
    c = correction.precheck(pol, defects, large, (15, 12), 0.45)
    assert c["mode"] == "whole" and "registration error" in c["why"]
    assert c["allowed_mm"] == pytest.approx(1.5 - 0.225, abs=1e-3)
    # a turn counts at the farthest defect
    turned = {"ok": True, "shift_mm": 0.3, "deg": 10.0, "scale": 1.0}
    assert correction.precheck(pol, defects, turned, (15, 12), 0.45)["mode"] == "whole"
    # not measured, or a poor fit: positions not trusted
    assert correction.precheck(pol, defects, None, (15, 12), 0.45)["mode"] == "whole"
    assert correction.precheck(pol, defects, {**small, "ok": False}, (15, 12), 0.45)["mode"] == "whole"
    # the paper's option, and forced local, whatever the error
    assert correction.precheck(_pol(correction="whole"), defects, small, None, 0.45)["mode"] == "whole"
    assert correction.precheck(_pol(correction="local"), defects, large, None, 0.45)["mode"] == "local"


def test_auto_never_local_for_spread_pores():
    pol = _pol()
    c = correction.share_check(pol, {"mode": "local", "why": ""}, local_time_s=30.0, whole_time_s=60.0)
    assert c["mode"] == "whole" and c["share"] == 0.5
    c = correction.share_check(pol, {"mode": "local", "why": ""}, local_time_s=10.0, whole_time_s=60.0)
    assert c["mode"] == "local"


def test_skip_rule():
    pol = _pol()
    holes = [_hole(0, 0), _hole(20, 0), _hole(40, 0)]
    info = {"mode": "local", "patches_points": [[0], [1], [2]], "clearance_mm": [0.05, 0.1, 0.0]}
    assert correction.skip_reinspect(pol, info, holes, 0.45)
    assert correction.skip_reinspect(_pol(skip_reinspect_small=False), info, holes, 0.45) is None
    assert correction.skip_reinspect(pol, {**info, "mode": "whole"}, holes, 0.45) is None
    assert correction.skip_reinspect(pol, {**info, "patches_points": [[0, 1], [2]]}, holes, 0.45) is None   # two in one patch
    assert correction.skip_reinspect(pol, {**info, "clearance_mm": [0.05, 2.0, 0.0]}, holes, 0.45) is None  # no line over it
    big = holes[:2] + [_hole(40, 0, area=2.0)]
    assert correction.skip_reinspect(pol, info, big, 0.45) is None
    gap = holes[:2] + [{"x_mm": 40, "y_mm": 0, "area_mm2": 0.3, "kind": "gap", "length_mm": 1.0}]
    assert correction.skip_reinspect(pol, info, gap, 0.45) is None
    assert correction.skip_reinspect(pol, {**info, "patches_points": [[0], [1]]}, holes, 0.45) is None     # one not ironed


def test_policy_options():
    p = Policy()
    assert p.correction == "auto" and p.skip_reinspect_small and p.local_max_share == 0.4
    assert Policy.from_dict({"correction": "whole"}).correction == "whole"
    with pytest.raises(Exception):
        Policy.from_dict({"correction": "patch"})
    with pytest.raises(Exception):
        Policy.from_dict({"local_max_share": 0.0})


def test_auto_on_a_real_layer(bellow02):
    """On the bellows: three holes on the wall are ironed locally; a gap along a whole wall and
    40 pores spread over the layer make local patches that cover most of it: whole."""
    lay = bellow02.layer(20)
    bb = lay.bbox
    reg = {"ok": True, "shift_mm": 0.05}
    pts = _outline_points(lay, 40)
    holes = [_hole(*pts[k]) for k in (0, 13, 26)]
    _, info = correction.plan_pass(bellow02, lay, _pol(), holes, reg, (), _bed(bellow02))
    assert info["mode"] == "local" and info["share"] < 0.2 and info["patches"] == 3
    length = bb[2] - bb[0]
    gap = {"x_mm": (bb[0] + bb[2]) / 2, "y_mm": bb[1] + 0.2, "area_mm2": length * 0.45, "kind": "gap", "length_mm": length}
    _, info = correction.plan_pass(bellow02, lay, _pol(), holes + [gap], reg, (), _bed(bellow02))
    assert info["mode"] == "whole" and "along a wall" in info["why"]
    # with its direction measured too (a capsule along the wall would be cheap): still the whole layer
    _, info = correction.plan_pass(bellow02, lay, _pol(), holes + [{**gap, "angle_deg": 0.0, "width_mm": 0.45}], reg, (),
                                   _bed(bellow02))
    assert info["mode"] == "whole" and "along a wall" in info["why"]
    pores = [_hole(float(x), float(y), 0.05) for x in np.linspace(bb[0] + 1, bb[2] - 1, 10) for y in np.linspace(bb[1] + 1, bb[3] - 1, 4)]
    _, info = correction.plan_pass(bellow02, lay, _pol(), pores, reg, (), _bed(bellow02))
    assert info["mode"] == "whole" and info["share"] > 0.4


def _check_local(pf, n, res):
    """The rules every local pass keeps, checked by the independent interpreter."""
    lay = pf.layer(n)
    after, _ = layer_states(pf, n)[1][n - 1]
    it = after.copy().run(res.gcode)
    floor = min([lay.z] + [m.start[2] for m in it.moves if m.kind == "extrude"]) if pf.vase_mode else lay.z
    for m in it.moves:
        assert m.end[2] >= floor - 1e-9, m.line
        if m.end[2] < m.start[2] - 1e-9:
            assert m.end[:2] == m.start[:2], m.line
        if pf.bed is not None:
            x0, y0, x1, y1 = pf.bed[:4]
            assert all(x0 - 1e-6 <= x <= x1 + 1e-6 and y0 - 1e-6 <= y <= y1 + 1e-6 for x, y in m.pts), m.line
    assert abs(non_print_e(it.moves)) < 1e-4
    assert it.fw == after.fw and it.state() == after.state()


@pytest.mark.parametrize("variant,relative_e", [(("--use-firmware-retraction",), True), ((), False),
                                                (("--retract-lift", "0.4"), True)])
def test_local_pass_on_prusaslicer_variants(slice_bellow, variant, relative_e):
    """Firmware retraction, absolute E, Z-hops: the planned local pass keeps every rule."""
    pf = index_file(str(slice_bellow(0.2, relative_e=relative_e, extra=variant)))
    n = len(pf.layers) // 2
    pts = _outline_points(pf.layer(n), 6)
    res = iron_pass(pf, n, points=pts, margin=1.2, bed=pf.bed, start_xy=pts[3])
    assert res.moves > 0
    _check_local(pf, n, res)


@pytest.mark.parametrize("name", CORPUS_FILES)
def test_local_pass_on_every_corpus_slicer(corpus, name):
    """Ten slicers' real files, a middle layer: points on its printed lines, the planned pass checked."""
    from clp_klipper.gcode.iron import layer_ops

    pf = index_file(str(corpus(name)))
    n = max(2, len(pf.layers) // 2)
    ops, _ = layer_ops(pf, pf.layer(n))
    ends = [o.end for o in ops if o.kind == "print" and o.end is not None]
    assert ends
    pts = [(e[0], e[1]) for e in (ends[k] for k in np.linspace(0, len(ends) - 1, 7).astype(int))]
    res = iron_pass(pf, n, points=pts, margin=1.5, bed=pf.bed, start_xy=(pts[0][0] + 30, pts[0][1]))
    assert res.moves > 0 and res.tour_mm <= res.input_tour_mm + 1e-6
    _check_local(pf, n, res)


# ------------------------------------------------------------------ gaps: capsules, not discs

def test_capsule_patches_merge_end_to_end():
    # two gaps on one line, their ends 1.5 mm apart: far apart as centres, nearly touching as capsules
    pts = [(0.0, 0.0), (6.5, 0.0)]
    axes = [(2.5, 0.0), (2.5, 0.0)]
    assert len(localplan.patches_of(pts, 0.5, 1.0)) == 2
    assert sorted(sorted(g) for g in localplan.patches_of(pts, 0.5, 1.0, axes)) == [[0, 1]]
    assert len(localplan.patches_of(pts, 0.5, 0.4, axes)) == 2
    # crossing axes touch whatever the radius
    assert localplan.axis_gap((-1, 0), (1, 0), (0, -1), (0, 1)) == 0.0
    assert localplan.axis_gap((0, 0), (2, 0), (3, 1), (3, 4)) == pytest.approx(math.hypot(1, 1))


def test_capsule_clips_moves_to_the_band_along_a_gap():
    from clp_klipper.gcode.iron import Op, _clip_to_points

    def spans(p0, p1):
        op = Op("print", (*p0, 0.2), (*p1, 0.2), 0.1, 1200.0)
        return _clip_to_points(op, [(0.0, 0.0)], [1.0], [(3.0, 0.0)])

    # along the gap, 0.5 mm beside it: from 1 mm before its axis' start to 1 mm past its end (x -4..4)
    (t0, t1), = spans((-10.0, 0.5), (10.0, 0.5))
    assert -10 + 20 * t0 == pytest.approx(-3 - math.sqrt(0.75)) and -10 + 20 * t1 == pytest.approx(3 + math.sqrt(0.75))
    assert spans((-10.0, 1.2), (10.0, 1.2)) == []                      # 1.2 mm beside it: outside
    (t0, t1), = spans((2.5, -5.0), (2.5, 5.0))                         # across it, near one end
    assert (-5 + 10 * t0, -5 + 10 * t1) == (pytest.approx(-1.0), pytest.approx(1.0))
    assert spans((4.5, -5.0), (4.5, 5.0)) == []                        # across, past the round end
    # a disc of the same radius around the centre keeps only the middle of the line along it
    from clp_klipper.gcode.iron import Op as _Op
    op = _Op("print", (-10.0, 0.5, 0.2), (10.0, 0.5, 0.2), 0.1, 1200.0)
    (t0, t1), = _clip_to_points(op, [(0.0, 0.0)], [1.0])
    assert 20 * (t1 - t0) == pytest.approx(2 * math.sqrt(0.75))


def test_gap_reach_follows_its_direction():
    gap = {"x_mm": 0, "y_mm": 0, "kind": "gap", "length_mm": 4.0, "width_mm": 0.4, "angle_deg": 90.0, "area_mm2": 1.6}
    r, ax = correction.reach_of(gap, 1.0)
    assert ax[0] == pytest.approx(0.0, abs=1e-9) and ax[1] == pytest.approx(1.8)     # half-length less half its width
    assert r == pytest.approx(0.2 + 1.0 + 2.0 * math.sin(math.radians(correction.GAP_ANGLE_TOL_DEG)))
    # margin past its edge every way: along, 1.8 + r >= 2 + 1; across, r >= 0.2 + 1
    assert 1.8 + r >= 3.0 and r >= 1.2
    assert correction.reach_of({**gap, "angle_deg": None}, 1.0) == (3.0, None)       # no direction: a disc
    assert correction.reach_of({"x_mm": 0, "y_mm": 0, "area_mm2": math.pi}, 1.0) == (pytest.approx(2.0), None)


def test_local_pass_along_a_gap_irons_less_and_covers_it(bellow02):
    lay = bellow02.layer(20)
    bb = lay.bbox
    gap = {"x_mm": (bb[0] + bb[2]) / 2, "y_mm": bb[1] + 0.2, "kind": "gap", "length_mm": 5.0, "width_mm": 0.45,
           "area_mm2": 5.0 * 0.45, "angle_deg": 0.0}
    reg = {"ok": True, "shift_mm": 0.05}
    _, cap = correction.plan_pass(bellow02, lay, _pol(correction="local"), [gap], reg, (), _bed(bellow02))
    _, disc = correction.plan_pass(bellow02, lay, _pol(correction="local"), [{**gap, "angle_deg": None}], reg, (),
                                   _bed(bellow02))
    assert cap["time_est_s"] < 0.8 * disc["time_est_s"]
    assert cap["clearance_mm"][0] <= 0.3
    r, ax = correction.reach_of(gap, 1.0)
    res = iron_pass(bellow02, 20, points=[(gap["x_mm"], gap["y_mm"])], radii=[r], axes=[ax], bed=_bed(bellow02))
    a, b = localplan.axis_ends((gap["x_mm"], gap["y_mm"]), ax)
    after, _ = layer_states(bellow02, 20)[1][19]
    it = after.copy().run(res.gcode)
    ironed = [m for m in it.moves if m.kind == "extrude"]
    assert ironed
    for m in ironed:      # every ironed line within the capsule
        for p in (m.start, m.end):
            assert localplan.dist_to_axis(p[:2], a, b) <= r + 1e-3     # coordinates written to 3 decimals
    _check_local(bellow02, 20, res)


# ------------------------------------------------------------------ start and end of a local pass

def test_local_pass_from_the_capture_height_ends_lifted_for_the_caller(bellow02):
    """Started from the capture pose (its Z known) the pass travels at that height, lowers onto its
    first piece, hops `lift` over walls, and ends lifted over its last piece to the next pose's
    height: filament, modes, E and feedrate as the layer left them, the position the caller's."""
    n = 20
    lay = bellow02.layer(n)
    pts = _outline_points(lay, 8)
    pose = (lay.bbox[0] - 30.0, lay.bbox[1] + 5.0, lay.z + 1.0)
    res = iron_pass(bellow02, n, points=pts, margin=1.2, bed=_bed(bellow02), lift=0.4, start_xy=pose[:2], start_z=pose[2],
                    leave="lifted", end_xy=pose[:2], leave_z=pose[2])
    after, _ = layer_states(bellow02, n)[1][n - 1]
    start = after.copy()
    start.x, start.y, start.z = pose       # the controller brought the nozzle to the pose
    it = start.copy().run(res.gcode)
    assert it.moves[0].end[2] == pytest.approx(pose[2])              # no climb over the capture height
    assert max(m.end[2] for m in it.moves) <= pose[2] + 1e-9
    edges = localplan.wall_edges([lp.points for lp in lay.loops])
    xy = [m for m in it.moves if m.kind == "travel" and m.end[:2] != m.start[:2]]
    assert xy[0].start[:2] == pytest.approx(pose[:2]) and xy[0].end[2] == pytest.approx(pose[2])   # over to the part
    for m in it.moves:
        assert m.end[2] >= lay.z - 1e-9
        if m.end[2] < m.start[2] - 1e-9:
            assert m.end[:2] == m.start[:2], m.line                  # down only straight down
        if m.kind == "travel" and m.end[:2] != m.start[:2] and m is not xy[0]:
            lifted = m.end[2] > lay.z + 1e-6
            assert lifted == localplan.crosses_wall(m.start[:2], m.end[:2], edges), m.line
            if lifted:
                assert m.end[2] == pytest.approx(lay.z + 0.4)          # the local hop's height
    last = [m for m in it.moves if m.kind == "extrude"][-1]
    assert (it.x, it.y) == pytest.approx(last.end[:2]) and it.z == pytest.approx(pose[2])
    assert abs(non_print_e(it.moves)) < 1e-4
    want, got = after.state(), it.state()
    for k in ("x", "y", "z"):
        want.pop(k), got.pop(k)
    assert got == want
    assert res.gcode.rstrip().endswith("(lifted: the caller moves on from here)")
    with pytest.raises(Exception):
        iron_pass(bellow02, n, points=pts, leave="nowhere")


def test_policy_local_hop():
    assert Policy().local_hop_mm == 0.4
    with pytest.raises(Exception):
        Policy.from_dict({"local_hop_mm": 0.0})


def test_chain_two_opt_never_travels_more_and_keeps_arcs():
    from clp_klipper.gcode.localplan import Piece, chain, travel_mm

    rng = np.random.default_rng(5)
    improved = 0
    for trial in range(40):
        pcs = []
        for k in range(int(rng.integers(3, 14))):
            p0 = (*rng.uniform(0, 6, 2), 0.2)
            p1 = (p0[0] + rng.uniform(-1.5, 1.5), p0[1] + rng.uniform(-1.5, 1.5), 0.2)
            pcs.append(Piece(None, p0, p1, 0.01, math.dist(p0, p1), 0, reversible=bool(rng.random() > 0.15)))
        fresh = lambda: [Piece(p.op, p.p0, p.p1, p.e, p.length, p.point, p.reversible) for p in pcs]  # noqa: E731
        nn = chain(fresh(), (0.0, 0.0), improve=False)
        opt = chain(fresh(), (0.0, 0.0))
        assert sorted(id(p.p0) for p in opt) == sorted(id(p.p0) for p in pcs)
        assert all(not p.reversed for p in opt if not p.reversible)          # arcs keep their direction
        assert travel_mm(opt, (0.0, 0.0), None) <= travel_mm(nn, (0.0, 0.0), None) + 1e-9
        improved += travel_mm(opt, (0.0, 0.0), None) < travel_mm(nn, (0.0, 0.0), None) - 1e-6
    assert improved > 0
