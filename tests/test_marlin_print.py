"""The Marlin streamer and `clp print --camera none` over a real pty to the firmware simulator
(the simulator stands in for the MK3S): a whole bellows print exactly once and in order,
Ctrl-C pause / resume / stop leaving the firmware in the stated state, resets, flat memory."""
from __future__ import annotations

import asyncio
import json
import os
import tracemalloc

import pytest

from clp_klipper.cli import main
from clp_klipper.control.ports import BedLimits
from clp_klipper.gcode.index import index_file
from clp_klipper.hosts.marlin.fakefw import FakeFirmware, Faults
from clp_klipper.hosts.marlin.host import (Segment, SafeMoves, Streamer, index_segments, pause_gcode, scan_segments,
                                           stop_gcode)
from clp_klipper.hosts.marlin.protocol import MarlinLink, clean


def commands_of(path, segments=None):
    """What the streamer must send: every command of the file (M105 and M110 are the link's own)."""
    out = []
    with open(path, "rb") as f:
        data = f.read()
    segs = segments or [Segment(None, 0, len(data))]
    for s in segs:
        for raw in data[s.byte_start:s.byte_end].decode().splitlines():
            c = clean(raw)
            if c and not c.startswith(("M105", "M110")):
                out.append(c)
    return out


@pytest.fixture
def fw():
    f = FakeFirmware(delay=0.0, heat_rate=5000.0)
    f.start()
    yield f
    f.stop()


def make(fw, path, segments=None, **kw):
    link = MarlinLink(fw.path, window=kw.pop("window", 4), ok_timeout=kw.pop("ok_timeout", 0.5)).open()
    return link, Streamer(link, path, segments, bed=BedLimits(0, 0, 250, 210, 210), **kw)


def test_segments_cover_the_file_exactly(bundled_bellow):
    path = bundled_bellow(0.3)
    size = os.path.getsize(path)
    for segs in (index_segments(index_file(path)), scan_segments(path)):
        assert segs[0].byte_start == 0 and segs[-1].byte_end == size
        assert all(a.byte_end == b.byte_start for a, b in zip(segs, segs[1:]))
        assert [s.layer for s in segs if s.layer] == list(range(1, 81))


def test_whole_bellows_print_every_line_once_in_order(fw, bundled_bellow):
    path = str(bundled_bellow(0.3))
    pf = index_file(path)
    segs = index_segments(pf)
    layers_seen = []

    async def on_layer(seg):
        layers_seen.append(seg.layer)

    link, st = make(fw, path, segs, on_layer=on_layer)
    with link:
        outcome = asyncio.run(st.run())
    assert outcome == "complete", st.message
    expected = commands_of(path)
    assert fw.numbered()[1:] == expected                       # checked on the firmware side
    assert layers_seen == list(range(1, 81))
    assert st.progress.percent == 100.0 and st.progress.layer == 80
    # where the nozzle went: the file's last position, as the stream's own bookkeeping says
    assert (fw.pos["X"], fw.pos["Y"], fw.pos["Z"]) == pytest.approx((st.modal.x, st.modal.y, st.modal.z))
    assert fw.target["T"] == 0.0 and not fw.motors_on         # the file's end G-code: M104 S0, M84


def _run_some(fw, bundled_bellow, layers=3):
    path = str(bundled_bellow(0.3))
    segs = index_segments(index_file(path))[: layers + 1]
    link, st = make(fw, path, segs)
    assert asyncio.run(st.run()) == "complete"
    return link, st, path, segs


def test_pause_parks_keeps_heaters_and_resume_restores(fw, bundled_bellow):
    link, st, _, _ = _run_some(fw, bundled_bellow)
    with link:
        x, y, z, e = fw.pos["X"], fw.pos["Y"], fw.pos["Z"], fw.pos["E"]
        heat = dict(fw.target)
        asyncio.run(st.pause())
        assert fw.pos["Z"] == pytest.approx(z + 10.0)          # lifted
        assert fw.pos["E"] == pytest.approx(e - 1.0)           # retracted
        assert (fw.pos["X"], fw.pos["Y"]) == (10.0, 10.0)      # parked at the front-left corner
        assert fw.target == heat and heat["T"] > 0             # heaters kept
        asyncio.run(st.resume())
        assert (fw.pos["X"], fw.pos["Y"], fw.pos["Z"]) == pytest.approx((x, y, z))
        assert fw.pos["E"] == pytest.approx(e)                 # retraction balanced
        assert fw.abs_xyz == st.modal.abs_xyz and fw.abs_e == st.modal.abs_e   # modes restored


def test_stop_retracts_lifts_heaters_and_motors_off(fw, bundled_bellow):
    link, st, _, _ = _run_some(fw, bundled_bellow)
    with link:
        z, e = fw.pos["Z"], fw.pos["E"]
        assert fw.target["T"] > 0 and fw.motors_on
        asyncio.run(st.stop("test"))
        assert fw.target == {"T": 0.0, "B": 0.0}
        assert not fw.motors_on and fw.fan == 0
        assert fw.pos["Z"] == pytest.approx(z + 10.0) and fw.pos["E"] < e
        assert st.outcome == "stopped"


def test_lift_never_leaves_the_build_volume():
    from clp_klipper.hosts.marlin.host import Modal

    m = Modal(x=100, y=100, z=205.0)
    bed = BedLimits(0, 0, 250, 210, 210)
    for seq in (pause_gcode(m, bed, SafeMoves()), stop_gcode(m, bed, SafeMoves())):
        lifts = [float(c.split("Z")[1].split()[0]) for c in seq if c.startswith("G1 Z")]
        assert all(205.0 + dz <= 209.0 + 1e-9 for dz in lifts)


def _interrupted_run(fw, bundled_bellow, answers):
    path = str(bundled_bellow(0.3))
    segs = index_segments(index_file(path))[:6]
    link = MarlinLink(fw.path, window=1, ok_timeout=0.5).open()
    st = Streamer(link, path, segs, bed=BedLimits(0, 0, 250, 210, 210))
    asked = []

    async def ask(q):
        asked.append(q)
        return answers.pop(0)

    async def go():
        task = asyncio.create_task(st.run(ask=ask))
        while st.progress.layer < 2:           # Ctrl-C in the middle of layer 2
            await asyncio.sleep(0.001)
        st.interrupt()
        return await task

    with link:
        outcome = asyncio.run(go())
    return outcome, st, asked, path, segs


def test_ctrl_c_stop(fw, bundled_bellow):
    outcome, st, asked, path, segs = _interrupted_run(fw, bundled_bellow, ["s"])
    assert outcome == "stopped" and asked == ["pause or stop? [p/s] "]
    assert fw.target == {"T": 0.0, "B": 0.0} and not fw.motors_on
    got = fw.numbered()[1:]
    sent_file = got[: len(got) - len(stop_gcode(st.modal, st.bed, st.moves))]
    assert sent_file == commands_of(path, segs)[: len(sent_file)]        # a prefix: nothing lost, nothing twice
    assert len(sent_file) < len(commands_of(path, segs))                 # and the rest was not sent


def test_ctrl_c_pause_then_resume_completes_exactly(fw, bundled_bellow):
    outcome, st, asked, path, segs = _interrupted_run(fw, bundled_bellow, ["p", "r"])
    assert outcome == "complete" and len(asked) == 2
    got = fw.numbered()[1:]
    i = got.index("M400")                                   # the pause sequence starts with M400
    park = pause_gcode(st.modal, st.bed, st.moves)
    n_park = len(park)
    j = i + n_park
    n_back = next(k for k in range(j, len(got)) if got[k] == "M400") + 1 - j + 3   # resume: ... M400 + modes
    file_lines = got[:i] + got[j + n_back:]
    assert file_lines == commands_of(path, segs)


def test_reset_mid_print_stops_with_a_clear_message_and_heaters_off(bundled_bellow):
    path = str(bundled_bellow(0.3))
    segs = index_segments(index_file(path))[:4]
    f = FakeFirmware(delay=0.0, heat_rate=5000.0, faults=Faults(reset_at=800))
    f.start()
    try:
        link, st = make(f, path, segs)
        with link:
            assert asyncio.run(st.run()) == "error"
        assert "reset" in st.message and "stopped" in st.message
        after = [e.cmd for e in f.executed[-6:] if e.n is not None]
        assert after[-4:] == ["M104 S0", "M140 S0", "M107", "M84"]
        assert f.target == {"T": 0.0, "B": 0.0} and not f.motors_on
    finally:
        f.stop()


def test_streaming_memory_is_flat(tmp_path, bundled_bellow):
    """Streaming a file twice as big needs no more memory: lines are read from disk as they go."""
    src = bundled_bellow(0.3).read_bytes()

    class NoLink:
        def pause_stream(self, *_):
            pass

    peaks = []
    for copies in (1, 2):
        big = tmp_path / f"big{copies}.gcode"
        big.write_bytes(src * copies)
        segs = scan_segments(str(big))
        st = Streamer(NoLink(), str(big), segs)
        tracemalloc.start()
        n = sum(1 for s in segs for _ in st._lines(s))
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        assert n == st.progress.lines > 25_000 * copies
    assert peaks[1] < peaks[0] * 1.5 + 50_000, peaks      # flat, not proportional to the file
    assert peaks[1] < 1_000_000, peaks


# ---------------------------------------------------------------- the command
def test_clp_print_camera_none_streams_and_reports(fw, bundled_bellow, tmp_path, capsys):
    path = str(bundled_bellow(0.3))
    rep = tmp_path / "rep"
    rc = main(["print", path, "--serial", fw.path, "--camera", "none", "--report", str(rep), "--window", "4",
               "--ok-timeout", "2"])
    assert rc == 0
    assert fw.numbered()[1:] == commands_of(path)
    data = json.loads((rep / "stream.json").read_text())
    assert data["outcome"] == "complete" and data["layers_sent"] == 80 and data["percent"] == 100.0
    err = capsys.readouterr().err
    assert "layer 80/80" in err and "print complete" in err


def test_clp_print_bad_port_is_one_line(bundled_bellow, capsys):
    rc = main(["print", str(bundled_bellow(0.3)), "--serial", "/dev/ttyNOPE", "--camera", "none"])
    assert rc == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("clp print: cannot open /dev/ttyNOPE") and "Traceback" not in "".join(err)


def test_clp_print_camera_needs_calibration(bundled_bellow, capsys):
    rc = main(["print", str(bundled_bellow(0.3)), "--serial", "/dev/ttyNOPE", "--camera", "v4l2:/dev/video0"])
    assert rc == 1 and "--calibration" in capsys.readouterr().err


def test_clp_print_closed_loop_wiring_with_recorded_frames(fw, bundled_bellow, tmp_path, capsys):
    """`clp print --camera files:...`: the controller runs after every layer (capture moves over the
    link, a frame per layer, detection), and both reports are written. Uniform frames: no defects."""
    import numpy as np
    import cv2

    from clp_klipper.hosts.sim import sim_camera_model

    src = str(bundled_bellow(0.3))
    segs = index_segments(index_file(src))
    part = tmp_path / "part.gcode"
    part.write_bytes(open(src, "rb").read()[: segs[5].byte_start])        # start G-code + 4 layers
    pf = index_file(str(part))
    cal = sim_camera_model(pf)
    cal.save(str(tmp_path / "cal.yaml"))
    w, h = cal.image_size
    for i in range(len(pf.layers)):
        cv2.imwrite(str(tmp_path / f"f{i:03d}.png"), np.full((h, w, 3), 150, np.uint8))
    rep = tmp_path / "rep"
    rc = main(["print", str(part), "--serial", fw.path, "--camera", f"files:{tmp_path}/f*.png",
               "--calibration", str(tmp_path / "cal.yaml"), "--report", str(rep), "--ok-timeout", "2"])
    assert rc == 0, capsys.readouterr().err
    report = json.loads((rep / "report.json").read_text())
    assert len(report["layers"]) == len(pf.layers)
    assert json.loads((rep / "stream.json").read_text())["closed_loop"] is True
    got = fw.numbered()[1:]
    file_cmds = commands_of(str(part))
    assert len(got) > len(file_cmds) and got.count("M400") >= len(pf.layers)   # the controller's moves ran too
    it = iter(got)
    assert all(c in it for c in file_cmds)            # the file's lines, in order, among them


def test_ctrl_c_during_the_controllers_turn_does_not_block_its_commands(fw, bundled_bellow):
    from clp_klipper.hosts.marlin.printer import MarlinPrinter

    path = str(bundled_bellow(0.3))
    segs = index_segments(index_file(path))[:4]
    link = MarlinLink(fw.path, ok_timeout=0.5).open()
    st = Streamer(link, path, segs, bed=BedLimits(0, 0, 250, 210, 210))
    printer = MarlinPrinter(link, bed=st.bed, modal=st.modal)

    async def on_layer(seg):
        if seg.layer == 2:
            st.interrupt()                                # Ctrl-C while the controller works
            await printer.send("G91\nG1 Z1 F600\nG1 Z-1 F600\nG90", 5.0)

    st.on_layer = on_layer

    async def ask(q):
        return "s"

    with link:
        assert asyncio.run(st.run(ask=ask)) == "stopped"
    got = fw.numbered()
    i = got.index("G1 Z1 F600")
    assert got[i - 1:i + 4] == ["G91", "G1 Z1 F600", "G1 Z-1 F600", "G90", "M400"]
    assert fw.target == {"T": 0.0, "B": 0.0} and not fw.motors_on


def test_real_ctrl_c_on_clp_print_stops_safely(bundled_bellow, tmp_path):
    """SIGINT to a running `clp print`, "s" typed at the prompt: the firmware ends heaters off,
    motors off, and the report says stopped."""
    import signal
    import subprocess
    import sys
    import time

    f = FakeFirmware(delay=0.001, heat_rate=5000.0)        # slow enough to interrupt mid-print
    f.start()
    rep = tmp_path / "rep"
    try:
        proc = subprocess.Popen([sys.executable, "-m", "clp_klipper", "print", str(bundled_bellow(0.3)),
                                 "--serial", f.path, "--camera", "none", "--report", str(rep)],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        end = time.monotonic() + 30
        while len(f.executed) < 600 and time.monotonic() < end:
            time.sleep(0.02)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate("s\n", timeout=60)
        assert proc.returncode == 1, err
        assert "pause or stop?" in out + err and "stopped by the user" in err
        assert f.target == {"T": 0.0, "B": 0.0} and not f.motors_on and f.fan == 0
        data = json.loads((rep / "stream.json").read_text())
        assert data["outcome"] == "stopped" and data["percent"] < 100
    finally:
        f.stop()


def test_plain_streamer_survives_a_failing_layer_index(fw, bundled_bellow, monkeypatch, capsys, tmp_path):
    import clp_klipper.gcode.index as index

    def broken(path):
        raise RuntimeError("index exploded")

    src = str(bundled_bellow(0.3))
    segs = index_segments(index_file(src))
    part = tmp_path / "part.gcode"
    part.write_bytes(open(src, "rb").read()[: segs[8].byte_start])
    path = str(part)
    monkeypatch.setattr(index, "index_file", broken)
    assert main(["print", path, "--serial", fw.path, "--camera", "none"]) == 0
    assert fw.numbered()[1:] == commands_of(path)
    assert "streaming by layer markers" in capsys.readouterr().err


def test_printer_port_over_the_link(fw):
    """MarlinPrinter: send waits for M400's ok, state from M114, M486 exclusions, notify on the LCD."""
    from clp_klipper.control.ports import Printer
    from clp_klipper.hosts.marlin.host import Modal
    from clp_klipper.hosts.marlin.printer import MarlinPrinter

    link = MarlinLink(fw.path, window=4).open()
    modal = Modal()
    p = MarlinPrinter(link, bed=BedLimits(0, 0, 250, 210, 210), modal=modal)
    assert isinstance(p, Printer)

    async def go():
        await p.send("G28\nG90\nG1 X50 Y60 Z5 F6000 ; to the pose\nM486 S0 A\"bellow\"\nM486 S1 A\"wipe\"\nM486 P1", 5.0)
        st = await p.state()
        await p.send("G1 X50.123 Y60.456", 5.0)
        precise = (await p.state()).position          # M114 says 50.12: the commanded 50.123 is kept
        fw.pos["X"] = 80.0                            # moved behind the stream's back (LCD jog)
        jogged = (await p.state()).position           # ... then the firmware's word wins
        await p.send("G1 X50 Y60", 5.0)
        ex = await p.excluded_objects()
        await p.notify("CLP: layer 3: 4 defects; ironing")
        await p.keepalive()
        return st, ex, await p.bed_limits(), precise, jogged

    with link:
        st, ex, bed, precise, jogged = asyncio.run(go())
    assert st.position == pytest.approx((50.0, 60.0, 5.0)) and st.held_by_us
    assert precise == (50.123, 60.456, 5.0) and jogged == (80.0, 60.46, 5.0)
    assert ex == {"wipe"} and fw.cancelled == {1}
    assert bed.xmax == 250
    cmds = fw.numbered()
    assert cmds[cmds.index("G1 X50 Y60 Z5 F6000") + 4] == "M400"           # send ends with M400
    assert any(c.startswith("M117 CLP: layer 3") for c in cmds)


def test_escalation_hands_the_print_to_the_user(fw, bundled_bellow):
    """The controller's escalation `pause` (printer.hand_to_user): parked, heaters on, the user decides."""
    from clp_klipper.hosts.marlin.printer import MarlinPrinter

    path = str(bundled_bellow(0.3))
    segs = index_segments(index_file(path))[:4]
    link = MarlinLink(fw.path, ok_timeout=0.5).open()
    st = Streamer(link, path, segs, bed=BedLimits(0, 0, 250, 210, 210))
    printer = MarlinPrinter(link, bed=st.bed, modal=st.modal, on_hand_to_user=st.request_user_pause)
    asked, seen = [], {}

    async def on_layer(seg):
        if seg.layer == 2:
            await printer.hand_to_user("3 defects remain after 2 passes")

    async def ask(q):
        asked.append(q)
        seen.update(z=fw.pos["Z"], T=fw.target["T"])
        return "r"

    st.on_layer = on_layer
    with link:
        assert asyncio.run(st.run(ask=ask)) == "complete"
    assert asked == ["paused (3 defects remain after 2 passes), heaters on. resume or stop? [r/s] "]
    assert seen["z"] == pytest.approx(0.6 + 10.0) and seen["T"] > 0        # parked above layer 2, hot
    got = [c for c in fw.numbered()[1:]]
    park = pause_gcode(st.modal, st.bed, st.moves)
    i = got.index("M400")
    assert got[i:i + len(park)] == park


def test_clp_print_refuses_compressed_and_binary_gcode(tmp_path, capsys):
    import gzip

    gz = tmp_path / "a.gcode.gz"
    gz.write_bytes(gzip.compress(b"G1 X1\n"))
    bg = tmp_path / "a.bgcode"
    bg.write_bytes(b"GCDE\x01\x00\x00\x00")
    for path, what in ((gz, "gunzip"), (bg, "binary G-code")):
        assert main(["print", str(path), "--serial", "/dev/ttyNOPE", "--camera", "none"]) == 1
        assert what in capsys.readouterr().err


def test_a_host_failure_mid_print_ends_in_a_safe_stop(fw, bundled_bellow, monkeypatch):
    """The firmware is fine but the host cannot go on (here: the file cannot be read any more):
    the print stops with the reason, and the printer is left retracted, lifted, heaters and motors off."""
    path = str(bundled_bellow(0.3))
    segs = index_segments(index_file(path))[:4]
    link, st = make(fw, path, segs)
    real = Streamer._lines

    def failing(self, seg):
        for i, c in enumerate(real(self, seg)):
            if seg.layer == 2 and i == 100:
                raise OSError("Input/output error")
            yield c

    monkeypatch.setattr(Streamer, "_lines", failing)
    with link:
        assert asyncio.run(st.run()) == "error"
    assert "cannot read layer 2" in st.message and "Input/output error" in st.message
    assert fw.target == {"T": 0.0, "B": 0.0} and not fw.motors_on
    assert fw.numbered()[-len(stop_gcode(st.modal, st.bed, st.moves)):] == stop_gcode(st.modal, st.bed, st.moves)
