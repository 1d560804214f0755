"""The printer's own controls during the closed loop: an LCD pause, a recoverable stop, an LCD
stop and a filament change landing while the controller captures or irons. The real controller,
the real layer turn of `clp print` (hosts/marlin/session.LayerTurn), the real link and pty, the
firmware simulator as the printer and rendered frames as the camera (as test_marlin_closedloop).
The rule checked on the firmware's side: once the owner has paused or cancelled, nothing of
clp's is sent; a pause asked for waits for a safe point (never mid-capture, never mid-ironing)."""
from __future__ import annotations

import asyncio
import threading

import pytest

from clp_klipper.control.controller import Controller
from clp_klipper.control.policy import Policy
from clp_klipper.control.ports import BedLimits
from clp_klipper.gcode.index import index_file
from clp_klipper.hosts.marlin.fakefw import FakeFirmware
from clp_klipper.hosts.marlin.host import Streamer, index_segments
from clp_klipper.hosts.marlin.printer import MarlinPrinter
from clp_klipper.hosts.marlin.protocol import MarlinLink, clean
from clp_klipper.hosts.marlin.session import LayerTurn
from clp_klipper.hosts.sim import DefectModel, SimCamera, SimPrinter, preset, sim_camera_model

BED = BedLimits(0, 0, 250, 210, 210)
N_LAYERS = 8


class TeePrinter(MarlinPrinter):
    """MarlinPrinter (the real link) with the simulated world kept in step for the camera."""

    def __init__(self, link, world, **kw):
        super().__init__(link, **kw)
        self.world = world
        self.on_send = None

    async def send(self, gcode, timeout):
        if self.on_send:
            self.on_send(gcode)
        await super().send(gcode, timeout)
        await self.world.send(gcode, timeout)


class HookCamera:
    def __init__(self, cam):
        self.cam, self.on_capture = cam, None

    async def capture(self, after, timeout):
        if self.on_capture:
            await self.on_capture()
        return await self.cam.capture(after, timeout)


class Rig:
    def __init__(self, path, tmp_path, fw_kw=None, window=1):
        pf = self.pf = index_file(path)
        self.path = path
        self.segs = index_segments(pf)[: N_LAYERS + 1]
        self.fw = FakeFirmware(**{"delay": 0.0, "heat_rate": 5000.0, "busy_interval": 0.1, **(fw_kw or {})})
        self.link = MarlinLink(self.fw.start(), window=window, ok_timeout=0.5).open()
        self.link.sent_log = []
        self.said = []
        self.st = Streamer(self.link, path, self.segs, bed=BED, say=self.said.append)
        self.world = SimPrinter(pf, DefectModel(pf, preset("poor"), seed=4), bed=BED)
        self.printer = TeePrinter(self.link, self.world, bed=BED, modal=self.st.modal)
        cal = sim_camera_model(pf, layers=pf.layers[:N_LAYERS])
        self.cam = HookCamera(SimCamera(self.world, cal, seed=4))
        self.ctl = Controller(pf, self.printer, self.cam, cal, Policy(threshold=1, settle_s=0.0, frames="none"),
                              report_dir=str(tmp_path))
        turn = LayerTurn(self.st, self.printer, self.ctl)

        async def on_layer(seg):
            self.world.print_layer(pf.layer(seg.layer))
            return await turn(seg)

        self.st.on_layer = on_layer

    def run(self):
        async def go():
            out = await self.st.run()
            await self.ctl.finish()
            return out
        try:
            return asyncio.run(go())
        finally:
            self.link.close()
            self.fw.stop()

    def file_lines(self):
        data = open(self.path, "rb").read()
        out = []
        for s in self.segs:
            out += [c for c in (clean(r) for r in data[s.byte_start:s.byte_end].decode().splitlines())
                    if c and not c.startswith(("M105", "M110"))]
        return out

    def names(self):
        return [name for name, _ in self.link.sent_log]

    def resume_when_paused(self, after_s=0.3):
        fw = self.fw

        def go():
            while not fw.paused:
                threading.Event().wait(0.01)
            threading.Event().wait(after_s)
            self.sent_when_paused = len(self.link.sent_log)
            fw.lcd_resume()
        t = threading.Thread(target=go, daemon=True)
        t.start()
        return t


def _is_ironing(gcode):
    return len(gcode.splitlines()) > 40


def _ironing_once(rig, action):
    state = {"armed": True}

    def on_send(gcode):
        if state["armed"] and _is_ironing(gcode):
            state["armed"] = False
            state["block"] = [c for c in (clean(s) for s in gcode.splitlines()) if c]
            state["layer"] = rig.st.progress.layer
            action(state)
    rig.printer.on_send = on_send
    return state


def _file_order_kept(rig):
    got = [c for name, c in rig.link.sent_log if name.startswith(("layer", "start/end"))]
    assert got == rig.file_lines()
    it = iter(rig.fw.effective()[1:])
    assert all(c in it for c in got)          # the firmware ran them all, in order


def test_lcd_pause_during_a_capture_waits_for_the_turn_then_m601(bundled_bellow, tmp_path):
    rig = Rig(str(bundled_bellow(0.3)), tmp_path)
    asked = {}

    async def on_capture():
        if rig.st.progress.layer == 3 and not asked:
            asked["at"] = len(rig.link.sent_log)
            rig.fw.lcd_pause()
            await asyncio.sleep(0.3)         # the frame is still being taken when the request comes
    rig.cam.on_capture = on_capture
    t = rig.resume_when_paused()
    assert rig.run() == "complete", rig.st.message
    t.join()
    names = rig.names()
    i = names.index("pause asked on the printer")
    # between the request and M601: only the end of that turn (return move, un-retraction), no file line
    between = names[asked["at"]:i]
    assert between and all(n in ("controller commands", "keepalive") for n in between)
    assert names[i - 1] == "controller commands"      # M601 once the turn was over (un-retracted: the turn's last send)
    rec3 = next(r for r in rig.ctl.record if r.index == 3)
    assert rec3.judged                                # the capture in progress finished and counted
    assert rig.sent_when_paused == i + 1              # nothing new while paused
    _file_order_kept(rig)
    assert rig.world.violations == []


def test_lcd_pause_during_ironing_finishes_the_pass_not_more(bundled_bellow, tmp_path):
    rig = Rig(str(bundled_bellow(0.3)), tmp_path)
    state = _ironing_once(rig, lambda s: rig.fw.after(20, rig.fw.lcd_pause))
    t = rig.resume_when_paused()
    assert rig.run() == "complete", rig.st.message
    t.join()
    assert "block" in state, "no layer was ironed"
    ran = rig.fw.numbered()
    m601 = ran.index("M601")
    block = state["block"]
    k = next(j for j in range(m601) if ran[j:j + len(block)] == block)
    assert k + len(block) < m601                          # the whole pass ran before the pause
    rec = next(r for r in rig.ctl.record if r.index == state["layer"])
    assert rec.passes == 1 and "safe point" in (rec.error or "")   # no re-inspection, no second pass
    assert ran[k + len(block)] == "M400"
    _file_order_kept(rig)
    assert rig.world.violations == []


def test_thermal_stop_during_ironing_nothing_of_ours_until_the_resume(bundled_bellow, tmp_path):
    """A stop that pauses the printer by itself mid-ironing: the rest of the pass, the return move,
    the re-inspection are not sent while it holds; after the resume the printer re-runs what it
    had not run, and the file's position, modes and E come back before the next layer."""
    rig = Rig(str(bundled_bellow(0.3)), tmp_path, fw_kw={"planner": 2}, window=4)
    held = {}

    def arm(state):
        rig.fw.after(15, rig.fw._thermal_stop)

    def on_owner(kind, text):
        held["sent"] = len(rig.link.sent_log)
    rig.st.on_owner.append(on_owner)
    state = _ironing_once(rig, arm)

    def recover():
        while not rig.fw.stopped:
            threading.Event().wait(0.01)
        threading.Event().wait(0.8)
        held["sent_at_resume"] = len(rig.link.sent_log)
        rig.fw.lcd_resume()
    t = threading.Thread(target=recover, daemon=True)
    t.start()
    assert rig.run() == "complete", rig.st.message
    t.join()
    assert held["sent_at_resume"] == held["sent"]            # nothing new written while it held
    assert sum(e.undone for e in rig.fw.executed) == 2
    names = rig.names()
    after = names[held["sent"]:]
    assert after[0] == "host commands"                       # the host's restore comes first ...
    rec = next(r for r in rig.ctl.record if r.index == state["layer"])
    assert rec.error and rec.passes <= 1
    _file_order_kept(rig)
    # the printer ends where the file left it, in the file's modes
    assert (rig.fw.pos["X"], rig.fw.pos["Y"], rig.fw.pos["Z"]) == pytest.approx((rig.st.modal.x, rig.st.modal.y, rig.st.modal.z))
    assert rig.fw.abs_e == rig.st.modal.abs_e and rig.fw.abs_xyz == rig.st.modal.abs_xyz


def test_lcd_stop_during_ironing_sends_nothing_more(bundled_bellow, tmp_path):
    rig = Rig(str(bundled_bellow(0.3)), tmp_path)
    state = _ironing_once(rig, lambda s: rig.fw.after(10, rig.fw.lcd_stop))
    assert rig.run() == "cancelled", rig.st.message
    assert "block" in state
    assert [e for e in rig.fw.executed[rig.fw.cancel_index:] if e.n is not None] == []
    assert len(rig.fw.after_cancel) <= 1
    assert (tmp_path / "report.json").exists()                # the report is written
    assert rig.fw.target == {"T": 0.0, "B": 0.0}              # as the printer left it (cooled down)


def test_filament_change_from_the_lcd_during_ironing_discards_the_layer(bundled_bellow, tmp_path):
    rig = Rig(str(bundled_bellow(0.3)), tmp_path, window=4)

    def arm(state):
        rig.fw.after(8, rig.fw.lcd_filament_change)

        def go():
            while rig.link.user_wait_since is None:
                threading.Event().wait(0.01)
            threading.Event().wait(1.0)                   # > --ok-timeout: the wait never times out
            rig.fw.user_continue()
        threading.Thread(target=go, daemon=True).start()
    state = _ironing_once(rig, arm)
    assert rig.run() == "complete", rig.st.message
    assert "block" in state and rig.fw.m600s == 1
    rec = next(r for r in rig.ctl.record if r.index == state["layer"])
    assert rec.skipped and rec.skipped.startswith("discarded") and not rec.judged
    assert len(rec.inspections) == 1                      # no re-inspection after the change
    ran = rig.fw.numbered()
    block = state["block"]
    assert any(ran[j:j + len(block)] == block for j in range(len(ran)))   # the pass went on, whole
    assert rig.link.stats.timeouts == 0
    _file_order_kept(rig)


def test_lcd_stop_during_a_capture_no_return_move(bundled_bellow, tmp_path):
    rig = Rig(str(bundled_bellow(0.3)), tmp_path)
    seen = {}

    async def on_capture():
        if rig.st.progress.layer == 2 and not seen:
            seen["before"] = len(rig.link.sent_log)
            rig.fw.lcd_stop()
            while not rig.link.cancelled:
                await asyncio.sleep(0.005)
    rig.cam.on_capture = on_capture
    assert rig.run() == "cancelled", rig.st.message
    assert len(rig.link.sent_log) == seen["before"]             # no return move, no un-retraction
    assert [e for e in rig.fw.executed[rig.fw.cancel_index:] if e.n is not None] == []
    rec2 = next(r for r in rig.ctl.record if r.index == 2)
    assert rec2.error and not rec2.corrected
    assert (tmp_path / "report.json").exists()


def test_pause_notice_during_the_capture_retraction_keeps_e_balanced(bundled_bellow, tmp_path):
    """The printer pauses itself while the turn's 1 mm retraction is on its way: whatever of it
    was written is balanced after the resume, exactly once."""
    rig = Rig(str(bundled_bellow(0.3)), tmp_path)
    armed = {"on": True}

    def on_send(gcode):
        if armed["on"] and gcode.startswith("M83\nG1 E-1") and rig.st.progress.layer == 3:
            armed["on"] = False
            rig.fw.after(2, lambda: (rig.fw._save_and_park(0), rig.fw._action("paused")))
    rig.printer.on_send = on_send
    t = rig.resume_when_paused()
    assert rig.run() == "complete", rig.st.message
    t.join()
    ran = rig.fw.effective()[1:]
    retracts = sum(1 for c in ran if c == "G1 E-1 F2100")
    unretracts = sum(1 for c in ran if c == "G1 E1 F2100")
    assert retracts == unretracts and not armed["on"]
    _file_order_kept(rig)
