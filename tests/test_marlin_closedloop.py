"""The closed loop over the Marlin host: the real controller, the real link and pty, the firmware
simulator as the printer, and rendered frames as the camera. A physical camera cannot run here,
so the camera renders what the simulated world (E's SimPrinter + defect model, fed every command
the controller sends) looks like; everything between the controller and the firmware is real."""
from __future__ import annotations

import asyncio

from clp_klipper.control.controller import Controller
from clp_klipper.control.policy import Policy
from clp_klipper.control.ports import BedLimits, LayerContext
from clp_klipper.gcode.index import index_file
from clp_klipper.hosts.marlin.fakefw import FakeFirmware
from clp_klipper.hosts.marlin.host import Streamer, index_segments
from clp_klipper.hosts.marlin.printer import MarlinPrinter
from clp_klipper.hosts.marlin.protocol import MarlinLink, clean
from clp_klipper.hosts.sim import DefectModel, SimCamera, SimPrinter, preset, sim_camera_model


class WorldTee:
    """The Printer port: MarlinPrinter (the real link) with a simulated world kept in step for the camera."""

    def __init__(self, real: MarlinPrinter, world: SimPrinter):
        self.real, self.world = real, world

    async def send(self, gcode, timeout):
        await self.real.send(gcode, timeout)
        await self.world.send(gcode, timeout)

    async def state(self):
        return await self.real.state()

    async def bed_limits(self):
        return await self.real.bed_limits()

    async def excluded_objects(self):
        return await self.real.excluded_objects()

    async def keepalive(self):
        await self.real.keepalive()

    async def notify(self, message):
        await self.real.notify(message)

    async def hand_to_user(self, reason):
        await self.real.hand_to_user(reason)


def test_closed_loop_print_every_line_and_correction_once_in_order(bundled_bellow, tmp_path):
    path = str(bundled_bellow(0.3))
    pf = index_file(path)
    n_layers = 8
    segs = index_segments(pf)[: n_layers + 1]
    bed = BedLimits(0, 0, 250, 210, 210)
    fw = FakeFirmware(delay=0.0, heat_rate=5000.0)
    link = MarlinLink(fw.start(), window=4, ok_timeout=2.0).open()
    link.sent_log = []
    try:
        streamer = Streamer(link, path, segs, bed=bed)
        world = SimPrinter(pf, DefectModel(pf, preset("poor"), seed=4), bed=bed)
        printer = WorldTee(MarlinPrinter(link, bed=bed, modal=streamer.modal), world)
        cal = sim_camera_model(pf, layers=pf.layers[:n_layers])
        cam = SimCamera(world, cal, seed=4)
        ctl = Controller(pf, printer, cam, cal, Policy(threshold=1, settle_s=0.0, frames="none"), report_dir=str(tmp_path))
        records = []

        async def on_layer(seg):
            world.print_layer(pf.layer(seg.layer))
            rec = await ctl.handle_layer(LayerContext(seg.layer, seg.z, seg.bbox))
            records.append(rec)
            return rec

        streamer.on_layer = on_layer

        async def go():
            out = await streamer.run()
            return out, await ctl.finish()

        outcome, summary = asyncio.run(go())
    finally:
        link.close()
        fw.stop()

    assert outcome == "complete", streamer.message
    assert [r.index for r in records] == list(range(1, n_layers + 1))
    assert all(r.error is None for r in records), [r.error for r in records]
    assert ctl.summary()["corrected_layers"] >= 1         # the loop really corrected something
    assert world.violations == []

    log = link.sent_log
    # the firmware executed exactly what the host sent, once each, in order
    assert fw.numbered()[0] == "M110 N1" and fw.numbered()[1:] == [c for _, c in log]
    # ... which is every line of the file, in order ...
    file_lines = [c for name, c in log if name.startswith(("layer", "start/end"))]
    expected = []
    data = open(path, "rb").read()
    for s in segs:
        expected += [c for c in (clean(r) for r in data[s.byte_start:s.byte_end].decode().splitlines())
                     if c and not c.startswith(("M105", "M110"))]
    assert file_lines == expected
    # ... and every line of every correction and capture move the controller sent, each followed by M400
    ctl_lines = [c for name, c in log if name == "controller commands"]
    want = []
    for block in world.sent:
        want += [c for c in (clean(s) for s in block.splitlines()) if c and not c.startswith(("M105", "M110"))]
        want.append("M400")
    assert ctl_lines == want
    assert any(r.corrected for r in records)
    # the report folder was written
    assert (tmp_path / "report.json").exists()
