"""The wipe tower on the Marlin host: one stroke per layer after the layer (and its
inspection), from a prepared file's WIPE_Z lines or from the wipe plan for an unprepared
file, checked on the firmware simulator's side of a real pty."""
from __future__ import annotations

import asyncio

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
