"""The wipe tower on the Marlin host: one stroke per layer after the layer (and its
inspection), from a prepared file's WIPE_Z lines or from the wipe plan for an unprepared
file, checked on the firmware simulator's side of a real pty."""
from __future__ import annotations

import asyncio

import pytest

from clp_klipper.control.ports import BedLimits
from clp_klipper.gcode.index import index_bytes, index_file
from clp_klipper.gcode.prepare import prepare_bytes
from clp_klipper.gcode.wipe import plan_wipe, wipe_stroke_gcode
from clp_klipper.hosts.marlin.fakefw import FakeFirmware
from clp_klipper.hosts.marlin.host import Streamer, index_segments
from clp_klipper.hosts.marlin.protocol import MarlinLink, clean

BED = BedLimits(0, 0, 250, 210, 210)
N = 5


def stream(path, pf, wipe=None, on_layer=None):
    fw = FakeFirmware(delay=0.0, heat_rate=5000.0)
    link = MarlinLink(fw.start(), window=4, ok_timeout=1.0).open()
    try:
        st = Streamer(link, path, index_segments(pf)[: N + 1], bed=BED, wipe=wipe, pf=pf, on_layer=on_layer)
        assert asyncio.run(st.run()) == "complete", st.message
        return fw.numbered()[1:], st
    finally:
        link.close()
        fw.stop()


def stroke_lines(plan, pf, n):
    lay = pf.layers[n - 1]
    return [c for c in (clean(l) for l in wipe_stroke_gcode(plan, n, lay.z, lay.height, lay.end_state).splitlines()) if c]


def test_unprepared_file_gets_a_stroke_after_every_inspection(bundled_bellow):
    path = str(bundled_bellow(0.3))
    pf = index_file(path)
    plan = plan_wipe(pf, bed=BED)
    seen = []

    async def on_layer(seg):
        seen.append(seg.layer)

    got, st = stream(path, pf, wipe=plan, on_layer=on_layer)
    assert seen == list(range(1, N + 1)) and st.wipes == N
    data = open(path, "rb").read()
    segs = index_segments(pf)
    pos = 0
    for n in range(1, N + 1):
        seg = segs[n]  # segs[0] is the start G-code
        layer_cmds = [c for c in (clean(r) for r in data[seg.byte_start:seg.byte_end].decode().splitlines())
                      if c and not c.startswith(("M105", "M110"))]
        want = stroke_lines(plan, pf, n)
        i = next(k for k in range(pos, len(got)) if got[k:k + len(want)] == want)
        # exactly the layer's own lines, then its stroke: the wipe never interrupts a layer
        assert got[i - len(layer_cmds):i] == layer_cmds
        pos = i + len(want)
    assert BED.contains(plan.x, plan.y) and BED.contains(plan.x + plan.size, plan.y + plan.size)


def test_prepared_file_wipe_lines_are_printed_not_sent_raw(bundled_bellow, tmp_path):
    src = bundled_bellow(0.3).read_bytes()
    prepared = prepare_bytes(src)
    path = tmp_path / "prepared.gcode"
    path.write_bytes(prepared)
    pf = index_bytes(prepared, path=str(path))
    got, st = stream(str(path), pf)
    assert not any(c.startswith(("WIPE_Z", "CAPTURE_LAYER")) for c in got)
    assert st.wipes == N
    plan = plan_wipe(index_bytes(src), bed=None)
    # the stroke printed for layer 1 is the one prepare described (same corner and size)
    xs = {round(float(w[1:]), 2) for c in got for w in c.split() if w.startswith("X")}
    assert round(plan.x, 2) in xs and round(plan.x + plan.size, 2) in xs


def _xy_targets(lines):
    out = []
    for c in lines:
        w = dict((t[0], t[1:]) for t in c.split() if t[0] in "GXYZE")
        if w.get("G") in ("0", "1") and ("X" in w or "Y" in w):
            out.append((float(w["X"]), float(w["Y"]), "E" in w))
    return out


@pytest.mark.parametrize("prepared", [False, True])
def test_capture_waits_over_the_wipe_start_and_the_stroke_follows(bundled_bellow, tmp_path, prepared):
    """The real layer turn of `clp print` and the real controller: the capture pose is the stroke's
    start (a planned wipe for the camera, or a file prepared for it), and after the capture the
    firmware gets the stroke from there, with no way back to the layer end in between."""
    from clp_klipper.control.controller import Controller
    from clp_klipper.control.policy import Policy
    from clp_klipper.hosts.marlin.printer import MarlinPrinter
    from clp_klipper.hosts.marlin.session import LayerTurn
    from clp_klipper.hosts.sim import DefectModel, SimCamera, SimPrinter, preset, sim_camera_model

    src = str(bundled_bellow(0.3))
    pf0 = index_file(src)
    cal = sim_camera_model(pf0)
    plan = plan_wipe(pf0, bed=BED, camera=cal, lift=1.0)
    assert plan.at_capture
    path, wipe = src, plan
    if prepared:
        path = str(tmp_path / "prepared.gcode")
        open(path, "wb").write(prepare_bytes(open(src, "rb").read(), bed=BED, camera=cal))
        wipe = None
    pf = index_file(path)
    fw = FakeFirmware(delay=0.0, heat_rate=5000.0)
    link = MarlinLink(fw.start(), window=4, ok_timeout=2.0).open()
    link.sent_log = []
    try:
        st = Streamer(link, path, index_segments(pf)[: N + 1], bed=BED, wipe=wipe, pf=pf0)
        world = SimPrinter(pf, DefectModel(pf, preset("good"), seed=2), bed=BED)

        class Tee(MarlinPrinter):
            async def send(self, gcode, timeout):
                await super().send(gcode, timeout)
                await world.send(gcode, timeout)

        printer = Tee(link, bed=BED, modal=st.modal)
        ctl = Controller(pf, printer, SimCamera(world, cal, seed=2), cal, Policy(threshold=99, settle_s=0.0, frames="none"))
        turn = LayerTurn(st, printer, ctl)
        recs = []

        async def on_layer(seg):
            world.layer = None                 # the world does not see the wipe: no restore check
            world.print_layer(pf.layer(seg.layer))
            rec = await turn(seg)
            recs.append(rec)
            return rec

        st.on_layer = on_layer
        assert asyncio.run(st.run()) == "complete", st.message
    finally:
        link.close()
        fw.stop()
    assert st.wipes == N and [r.index for r in recs] == list(range(1, N + 1))
    assert all(r.at_wipe and r.error is None for r in recs), [(r.error, r.at_wipe) for r in recs]
    assert not [v for v in world.violations if "below" in v or "outside" in v or "diagonal" in v]
    ax, ay = plan.capture_xy
    log = [c for _, c in link.sent_log]
    starts = [i for i, c in enumerate(log) if c.startswith("G1 X") and _xy_targets([c])[0][:2] == pytest.approx((ax, ay))
              and not _xy_targets([c])[0][2]]
    assert len(starts) == 2 * N         # per layer: the controller's capture move, the wipe's travel
    for i in starts[::2]:
        after = _xy_targets(log[i:])[:5]
        # the capture move, the wipe's own travel (not moving: it is there), then the stroke's three lines
        assert [p[:2] for p in after[:2]] == [pytest.approx((ax, ay))] * 2
        assert [p[2] for p in after[:5]] == [False, False, True, True, True]
