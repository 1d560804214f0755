"""The MK3S as its owner uses it, streaming (no camera): the printer's own knob and menu during
a host print (LCD pause, resume, stop), filament changes (from the file, the LCD, a runout),
recoverable stops and kills, the start-of-print checks and the 10 s rule. Each event is
injected into the simulated firmware on a real pty; what the printer ran is checked on its side."""
from __future__ import annotations

import asyncio
import json
import threading

import pytest

from clp_klipper.cli import main
from clp_klipper.control.ports import BedLimits
from clp_klipper.gcode.index import index_file
from clp_klipper.hosts.marlin.fakefw import FakeFirmware, Faults
from clp_klipper.hosts.marlin.host import Streamer, index_segments
from clp_klipper.hosts.marlin.protocol import MarlinLink, parse_reply
from test_marlin_print import commands_of

BED = BedLimits(0, 0, 250, 210, 210)


def commands(path, segs):
    return commands_of(path, segs)


def start(fw_kw=None):
    fw = FakeFirmware(**{"delay": 0.0002, "heat_rate": 5000.0, "busy_interval": 0.1, **(fw_kw or {})})
    fw.start()
    return fw


def streamer(fw, path, layers=4, window=1, ok_timeout=0.5, **kw):
    segs = index_segments(index_file(path))[: layers + 1]
    link = MarlinLink(fw.path, window=window, ok_timeout=ok_timeout).open()
    said = []
    st = Streamer(link, path, segs, bed=BED, say=said.append, **kw)
    return link, st, segs, said


def run(st, **kw):
    return asyncio.run(st.run(**kw))


def file_part(tmp_path, src, layers, insert=None, start_lines=()):
    """The bellows file cut after `layers` layers; `insert` = (layer, line) put at the layer's middle."""
    segs = index_segments(index_file(src))
    data = open(src, "rb").read()
    body = data[: segs[layers + 1].byte_start].decode()
    if insert:
        layer, line = insert
        s = segs[layer]
        mid = (s.byte_start + s.byte_end) // 2
        cut = body.index("\n", mid) + 1
        body = body[:cut] + line + "\n" + body[cut:]
    if start_lines:
        body = "\n".join(start_lines) + "\n" + body
    p = tmp_path / "part.gcode"
    p.write_text(body)
    return str(p)


# ---------------------------------------------------------------- parsing
@pytest.mark.parametrize("text,action", [("// action:pause", "pause"), ("//action:paused", "paused"),
                                         ("// action:resumed", "resumed"), ("//action:cancel", "cancel"),
                                         ("//action:prompt_begin Filament runout", "prompt_begin")])
def test_action_lines_both_spellings(text, action):
    r = parse_reply(text)
    assert r.kind == "action" and r.action == action


def test_supervision_is_not_fatal_but_kill_is():
    assert parse_reply("Error:Printer stopped due to errors. Supervision required.").kind == "supervision"
    assert parse_reply("echo:Hotend fan error. Supervision required.").kind == "supervision"
    assert parse_reply("Error:Printer halted. kill() called!").kind == "fatal"
    assert parse_reply("echo:busy: paused for user").user and not parse_reply("echo:busy: processing").user


# ---------------------------------------------------------------- pause / resume from the LCD
@pytest.mark.parametrize("prefix", ["// action:", "//action:"])
def test_lcd_pause_mid_layer_m601_then_resume_completes_exactly(bundled_bellow, prefix):
    fw = start({"action_prefix": prefix})
    path = str(bundled_bellow(0.3))
    link, st, segs, said = streamer(fw, path, window=4)
    state = {}

    def resume_when_paused():
        while not fw.paused:
            threading.Event().wait(0.01)
        state["parked"] = dict(fw.pos)
        threading.Event().wait(0.3)                     # the owner looks at the part a while
        state["while_paused"] = list(fw.while_paused)
        fw.lcd_resume()

    fw.after(700, fw.lcd_pause)
    t = threading.Thread(target=resume_when_paused)
    t.start()
    try:
        with link:
            assert run(st) == "complete", st.message
        t.join()
        got = fw.effective()[1:]
        assert got.count("M601") == 1
        i = got.index("M601")
        assert got[:i] + got[i + 1:] == commands(path, segs)      # every line once, in order
        assert state["while_paused"] == []                        # nothing sent once the pause was asked
        assert state["parked"]["X"] == 50.0                       # the printer parked itself ...
        assert link.stats.holds == 1 and link.held is None        # ... the link held, then let go
        assert any("pause asked on the printer" in s for s in said)
        assert [e["kind"] for e in st.owner_events] == ["pause", "paused", "resumed"]
    finally:
        fw.stop()


def test_thermal_stop_keeps_the_stream_and_resends_the_unrun_moves(bundled_bellow):
    """A recoverable thermal stop: the printer pauses with moves still in its planner, drops the
    lines that keep arriving (Resend, busy), and asks for the oldest line not run at the resume."""
    fw = start({"planner": 3, "faults": Faults(thermal_at=900)})
    path = str(bundled_bellow(0.3))
    link, st, segs, said = streamer(fw, path, window=4)

    def recover():
        while not fw.stopped:
            threading.Event().wait(0.01)
        threading.Event().wait(1.2)              # longer than --ok-timeout: no probing, no giving up
        fw.lcd_resume()

    t = threading.Thread(target=recover)
    t.start()
    try:
        with link:
            assert run(st) == "complete", st.message
        t.join()
        assert fw.effective()[1:] == commands(path, segs)
        undone = [e for e in fw.executed if e.undone]
        assert len(undone) == 3 and all(e.n is not None for e in undone)   # run again after the resume
        assert len(fw.numbered()) == len(fw.effective()) + 3
        assert len(fw.while_paused) <= 4                     # at most the window was on its way
        assert link.stats.timeouts == 0
        assert any("Supervision required" in s for s in said)
        assert "supervision" in [e["kind"] for e in st.owner_events]
    finally:
        fw.stop()


def test_lcd_stop_sends_nothing_more_and_reports(bundled_bellow, tmp_path, capsys):
    fw = start()
    rep = tmp_path / "rep"
    fw.after(900, fw.lcd_stop)
    try:
        rc = main(["print", str(bundled_bellow(0.3)), "--serial", fw.path, "--camera", "none", "--report", str(rep),
                   "--ok-timeout", "0.5"])
        assert rc == 1
        assert fw.cancelled_print and len(fw.after_cancel) <= 1           # window 1: one line was on its way
        data = json.loads((rep / "stream.json").read_text())
        assert data["outcome"] == "cancelled" and "cancelled" in data["message"]
        assert [e["kind"] for e in data["printer_events"]][-1] == "cancel"
        assert [e for e in fw.executed[fw.cancel_index:] if e.n is not None] == []   # no end sequence of ours
        err = capsys.readouterr().err
        assert "Traceback" not in err and err.count("cancelled the print") >= 1
    finally:
        fw.stop()


def test_error_then_cancel_is_one_line_with_the_error(bundled_bellow):
    fw = start({"faults": Faults(error_cancel_at=600)})
    path = str(bundled_bellow(0.3))
    link, st, segs, said = streamer(fw, path)
    try:
        with link:
            assert run(st) == "cancelled"
        assert "Crash detected" in st.message and "\n" not in st.message
        assert fw.after_cancel == [] or len(fw.after_cancel) <= 1
        n_run = len(fw.numbered())
        assert n_run < len(commands(path, segs))
    finally:
        fw.stop()


def test_kill_stops_at_once_in_one_line_and_in_the_report(bundled_bellow, tmp_path, capsys):
    fw = start({"faults": Faults(kill_at=700)})
    rep = tmp_path / "rep"
    try:
        rc = main(["print", str(bundled_bellow(0.3)), "--serial", fw.path, "--camera", "none", "--report", str(rep),
                   "--ok-timeout", "0.5"])
        assert rc == 1
        data = json.loads((rep / "stream.json").read_text())
        assert data["outcome"] == "error" and "kill() called" in data["message"]
        err = capsys.readouterr().err
        assert sum("kill() called" in line for line in err.splitlines() if not line.startswith("layer")) >= 1
        assert "Traceback" not in err
    finally:
        fw.stop()


def test_other_actions_are_logged_never_fatal(bundled_bellow):
    fw = start()
    path = str(bundled_bellow(0.3))
    link, st, segs, said = streamer(fw, path, layers=2)
    fw.after(300, lambda: fw._action("prompt_begin Filament runout"))
    fw.after(310, lambda: fw._action("notification Hello"))
    try:
        with link:
            assert run(st) == "complete", st.message
        assert fw.numbered()[1:] == commands(path, segs)
        kinds = [e["kind"] for e in st.owner_events]
        assert kinds == ["action", "action"]
        assert any("prompt_begin" in s for s in said)
    finally:
        fw.stop()


# ---------------------------------------------------------------- filament change
def _continue_after(fw, link, seconds):
    def go():
        while link.user_wait_since is None:
            threading.Event().wait(0.01)
        threading.Event().wait(seconds)
        fw.user_continue()
    t = threading.Thread(target=go)
    t.start()
    return t


def test_m600_in_the_file_waits_without_timing_out_and_discards_the_layer(bundled_bellow, tmp_path):
    path = file_part(tmp_path, str(bundled_bellow(0.3)), 3, insert=(2, "M600 ; filament change"))
    fw = start()
    link, st, segs, said = streamer(fw, path, layers=3, ok_timeout=0.3)
    seen, lines = [], []

    async def on_layer(seg):
        seen.append((seg.layer, st.discard_reason(seg.layer)))

    st.on_layer = on_layer
    t = _continue_after(fw, link, 1.0)                  # minutes on a real printer; > --ok-timeout here
    try:
        with link:
            assert run(st, on_progress=lambda p: lines.append(p.line())) == "complete", st.message
        t.join()
        assert fw.numbered()[1:] == commands(path, segs) and fw.m600s == 1
        assert link.stats.timeouts == 0 and link.stats.user_waits == 1
        discarded = [layer for layer, why in seen if why]
        assert discarded == [2]
        assert any("waits for you" in ln for ln in lines)             # on the progress line
    finally:
        fw.stop()


@pytest.mark.parametrize("how", ["lcd", "runout"])
def test_m600_from_the_lcd_or_a_runout(bundled_bellow, how):
    fw = start()
    path = str(bundled_bellow(0.3))
    link, st, segs, said = streamer(fw, path, window=4)
    fw.after(800, fw.lcd_filament_change if how == "lcd" else fw.runout)
    t = _continue_after(fw, link, 0.6)
    try:
        with link:
            assert run(st) == "complete", st.message
        t.join()
        assert fw.numbered()[1:] == commands(path, segs) and fw.m600s == 1
        cmds = [e.cmd for e in fw.executed]
        i = cmds.index("M600")
        numbered_before = sum(1 for e in fw.executed[:i] if e.n is not None)
        # the LCD's M600 runs behind what was received (up to the buffer); a runout's at once
        if how == "runout":
            assert numbered_before == 800 + 1
        else:
            assert 800 + 1 <= numbered_before <= 800 + 1 + 4
        assert link.stats.timeouts == 0
    finally:
        fw.stop()


# ---------------------------------------------------------------- start-of-print checks
@pytest.mark.parametrize("mode", ["warn", "strict"])
def test_m862_checks_pass_through_with_the_answer_shown(bundled_bellow, tmp_path, mode):
    checks = ['M862.3 P "MK3S" ; printer model check', "M862.1 P0.6 ; nozzle diameter check", "M115 U3.14.0",
              "M862.1 Q"]
    path = file_part(tmp_path, str(bundled_bellow(0.3)), 2, start_lines=checks)
    fw = start({"check_mode": mode, "check_wait": 0.8})
    link, st, segs, said = streamer(fw, path, layers=2, ok_timeout=0.3)
    try:
        with link:
            outcome = run(st)
        shown = "\n".join(said)
        assert "M862.1 P0.6: echo:Printer nozzle diameter differs" in shown
        if mode == "warn":
            assert outcome == "complete", st.message
            assert fw.numbered()[1:] == commands(path, segs)
            assert "New firmware version available" in shown and "M862.1 Q: 0.40" in shown
            assert link.stats.timeouts == 0
        else:
            assert outcome == "cancelled" and "cancelled" in st.message
            assert fw.numbered()[-1].startswith("M862.1 P0.6")
    finally:
        fw.stop()


# ---------------------------------------------------------------- the 10 s rule
@pytest.mark.parametrize("keepalive", [0.3, None])
def test_ten_second_rule_while_the_host_holds_a_layer(bundled_bellow, keepalive):
    """The LCD offers Pause/Stop only while G commands arrive (10 s on the MK3S; 1.2 s here). A
    turn longer than that keeps the menu with G4 P0; without it the menu is lost (the control)."""
    fw = start({"usb_timeout": 1.2})
    path = str(bundled_bellow(0.3))
    link, st, segs, said = streamer(fw, path, layers=2, keepalive_s=keepalive)
    menu = []

    async def slow_turn(seg):                 # capture + detection that take a while
        await asyncio.sleep(2.0)
        menu.append(fw.menu_has_pause())

    st.on_layer = slow_turn
    try:
        with link:
            assert run(st) == "complete", st.message
        file_cmds = [c for c in fw.numbered()[1:] if c != "G4 P0"]
        assert file_cmds == commands(path, segs)
        if keepalive:
            assert fw.menu_lost == 0 and all(menu) and st.keepalives >= 2
        else:
            assert fw.menu_lost >= 1 and not any(menu) and st.keepalives == 0
    finally:
        fw.stop()


def test_restore_after_a_cut_turn_balances_the_retraction_before_the_e_coordinate():
    """The file's absolute E comes back after the un-retraction: its next move extrudes what it says."""
    from clp_klipper.hosts.marlin.host import Modal, SafeMoves, restore_gcode

    m = Modal(x=100.0, y=90.0, z=5.0, e=123.4, f=1800.0, abs_xyz=True, m83=False)
    seq = restore_gcode(m, BED, SafeMoves(), unretract=1.0)
    fw = FakeFirmware()
    fw.pos.update(X=40.0, Y=40.0, Z=5.2, E=50.0)
    fw._m83 = True
    for c in seq:
        fw._run(c)
    assert (fw.pos["X"], fw.pos["Y"], fw.pos["Z"]) == (100.0, 90.0, 5.0)
    assert fw.pos["E"] == 123.4 and fw.abs_e and fw.abs_xyz and fw.feedrate == 1800.0
    assert seq.index("G1 E1 F2100") < seq.index("G92 E123.40000")
    lifted = [c for c in seq if c.startswith("G1 Z") and "F" in c]
    assert lifted[0] == "G1 Z1.000 F600"                     # up before travelling over the part


def test_ctrl_c_while_the_printer_holds_the_print_sends_nothing(bundled_bellow):
    fw = start()
    path = str(bundled_bellow(0.3))
    link, st, segs, said = streamer(fw, path)
    asked = []

    async def ask(q):
        asked.append(q)
        return "s"

    async def go():
        task = asyncio.create_task(st.run(ask=ask))
        while not link.held:
            await asyncio.sleep(0.005)
        n = len(fw.rx)
        st.interrupt()                               # Ctrl-C at the host while paused on the printer
        out = await task
        return out, n

    fw.after(500, fw.lcd_pause)
    try:
        with link:
            outcome, n_rx = asyncio.run(go())
        assert outcome == "stopped" and asked == []                   # nothing to ask: nothing may move
        assert "stop it from its panel" in st.message
        assert fw.paused and fw.target["T"] > 0                       # left as the owner left it
        assert [c for t, num, c in fw.rx[n_rx:] if num is not None] == []
    finally:
        fw.stop()


def test_a_firmware_that_does_not_pause_on_m601_gets_the_hosts_own_pause(bundled_bellow, monkeypatch):
    """`// action:pause` from a firmware whose M601 does nothing: the host parks itself and asks."""
    fw = start()
    real = fw._run

    def no_m601(cmd):
        return ["ok"] if cmd.startswith("M601") else real(cmd)

    monkeypatch.setattr(fw, "_run", no_m601)
    path = str(bundled_bellow(0.3))
    link, st, segs, said = streamer(fw, path, layers=3)
    asked = []

    async def ask(q):
        asked.append(q)
        return "r"

    fw.after(500, fw.lcd_pause)
    try:
        with link:
            assert run(st, ask=ask) == "complete", st.message
        assert asked and "did not pause itself" in asked[0]
        assert "M601" in fw.numbered()
    finally:
        fw.stop()
