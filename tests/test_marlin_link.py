"""The Marlin link against the simulated firmware behind a real pty: exactly-once delivery,
faults (corruption, dropped oks, spurious resends, stalls), resets, kills, busy, URLs.
The firmware simulator stands in for the printer (no MK3S here); the pty and pyserial are real."""
from __future__ import annotations

import socket
import threading
import time

import pytest

from clp_klipper.errors import PrinterError
from clp_klipper.hosts.marlin.fakefw import FakeFirmware, Faults
from clp_klipper.hosts.marlin.protocol import MarlinLink, clean


def file_commands(path, n=None, skip_setup=True):
    """The file's commands as the firmware must see them (M105 is never sent: see protocol.py)."""
    out, started = [], not skip_setup
    with open(path) as f:
        for raw in f:
            if raw.startswith(";LAYER_CHANGE"):
                started = True
            c = clean(raw)
            if started and c and not c.startswith("M105"):
                out.append(c)
                if n and len(out) >= n:
                    break
    return out


def file_part(bundled_bellow, n=3000):
    return file_commands(bundled_bellow(0.3), n)


def run_lines(lines, fw_kw=None, **link_kw):
    fw = FakeFirmware(**(fw_kw or {}))
    port = fw.start()
    try:
        with MarlinLink(port, **link_kw) as link:
            link.open()
            link.run(lines, timeout=120)
            return fw, link
    finally:
        fw.stop()


def executed_file_lines(fw):
    got = fw.numbered()
    assert got[0].startswith("M110")
    return got[1:]


@pytest.mark.parametrize("window", [1, 4])
def test_every_line_once_in_order(bundled_bellow, window):
    lines = file_part(bundled_bellow, 4000)
    fw, link = run_lines(lines, {"delay": 0.0}, window=window)
    assert executed_file_lines(fw) == lines
    assert link.stats.resent == 0 and link.stats.timeouts == 0


@pytest.mark.parametrize("window", [1, 4])
def test_corrupted_lines_and_dropped_oks_lose_and_duplicate_nothing(bundled_bellow, window):
    lines = file_part(bundled_bellow, 3000)
    fw, link = run_lines(lines, {"delay": 0.0, "faults": Faults(corrupt_rate=0.01, drop_ok_rate=0.01), "seed": 7},
                         window=window, ok_timeout=0.05)
    assert fw.counts["corrupted"] >= 10 and fw.counts["dropped_oks"] >= 10   # the faults really happened
    assert executed_file_lines(fw) == lines
    assert link.stats.resyncs > 0


@pytest.mark.parametrize("ok_after_resend", [True, False])   # Prusa-Firmware / Marlin 2 style
def test_spurious_resends(bundled_bellow, ok_after_resend):
    lines = file_part(bundled_bellow, 2000)
    fw, link = run_lines(lines, {"delay": 0.0, "ok_after_resend": ok_after_resend,
                                 "faults": Faults(spurious_resend_rate=0.02), "seed": 3}, window=4, ok_timeout=0.05)
    assert fw.counts["spurious_resends"] >= 10
    assert executed_file_lines(fw) == lines


def test_stall_probes_the_firmware_instead_of_hanging(bundled_bellow):
    lines = file_part(bundled_bellow, 300)
    fw, link = run_lines(lines, {"delay": 0.0, "faults": Faults(stall_at={50: 0.6})}, ok_timeout=0.15)
    assert link.stats.timeouts >= 1 and link.stats.probes >= 1
    assert "M105" in [e.cmd for e in fw.executed if e.n is None]      # the probe reached the firmware
    assert executed_file_lines(fw) == lines


def test_silent_printer_fails_clearly_instead_of_hanging():
    fw = FakeFirmware(delay=0.0, faults=Faults(stall_at={5: 30.0}))
    port = fw.start()
    try:
        with MarlinLink(port, ok_timeout=0.1, max_probes=3) as link:
            link.open()
            t = time.monotonic()
            with pytest.raises(PrinterError, match="stopped answering"):
                link.run([f"G1 X{i}" for i in range(20)], timeout=10)
            assert time.monotonic() - t < 3
    finally:
        fw.stop()


def test_reset_mid_print_is_fatal_with_a_clear_message(bundled_bellow):
    lines = file_part(bundled_bellow, 500)
    fw = FakeFirmware(delay=0.0, faults=Faults(reset_at=201))
    port = fw.start()
    try:
        with MarlinLink(port, window=4, ok_timeout=0.2) as link:
            link.open()
            with pytest.raises(PrinterError, match="reset"):
                link.run(lines, timeout=20)
            assert getattr(link.fatal, "reset", False)
            ran = executed_file_lines(fw)
            assert ran == lines[:200]          # nothing after the reset ran
    finally:
        fw.stop()


def test_kill_is_fatal(bundled_bellow):
    lines = file_part(bundled_bellow, 300)
    fw = FakeFirmware(delay=0.0, faults=Faults(kill_at=100))
    port = fw.start()
    try:
        with MarlinLink(port, ok_timeout=0.2) as link:
            link.open()
            with pytest.raises(PrinterError, match="halted"):
                link.run(lines, timeout=20)
    finally:
        fw.stop()


def test_busy_on_long_moves_keeps_the_link_alive():
    # a 20 mm move at 1000 mm/min takes 1.2 s, three times the ok-timeout: busy lines keep it alive
    fw, link = run_lines(["G91", "G1 X20 F1000", "G1 X-20 F1000", "G90"],
                         {"delay": 0.0, "move_time_scale": 1.0, "busy_interval": 0.05}, ok_timeout=0.4)
    assert link.stats.busy >= 20
    assert link.stats.timeouts == 0
    assert fw.numbered()[1:] == ["G91", "G1 X20 F1000", "G1 X-20 F1000", "G90"]


def test_heating_temperatures_exposed():
    fw, link = run_lines(["M140 S60", "M104 S215", "M109 S215", "M190 S60"],
                         {"delay": 0.0, "heat_rate": 400.0, "temp_interval": 0.05}, ok_timeout=0.3)
    assert link.temps["T"][1] == 215.0 and link.temps["B"][1] == 60.0
    assert link.temps["T"][0] > 150.0
    assert abs(fw.temp["T"] - 215.0) < 1.0 and abs(fw.temp["B"] - 60.0) < 1.0
    assert link.stats.timeouts == 0       # temperature reports during M109/M190 count as alive


def test_position_tracked_by_the_firmware_and_m114():
    fw, link = run_lines(["G28", "G90", "M83", "G1 X10 Y20 Z0.3 F3000", "G1 X30 E1.5", "G91", "G1 Y5 E-0.5", "G90", "M114"],
                         {"delay": 0.0})
    assert fw.pos == pytest.approx({"X": 30.0, "Y": 25.0, "Z": 0.3, "E": 1.0})
    assert link.position == pytest.approx((30.0, 25.0, 0.3, 1.0))


def test_firmware_errors_are_surfaced_with_context():
    seen = []
    fw = FakeFirmware(delay=0.0)
    port = fw.start()
    try:
        with MarlinLink(port, on_message=lambda k, t: seen.append((k, t))) as link:
            link.open()
            link.run(["G1 X1", "G1 X2"], timeout=5)
            fw.say("Error:Heater decoupled")
            end = time.monotonic() + 2
            while not link.errors and time.monotonic() < end:
                time.sleep(0.01)
            assert link.errors and "Heater decoupled" in link.errors[0] and "N3" in link.errors[0]
            assert any(k == "error" and "Heater decoupled" in t for k, t in seen)
            link.run(["G1 X3"], timeout=5)                   # not fatal: the link goes on
    finally:
        fw.stop()


def test_socket_url_through_a_network_bridge(bundled_bellow):
    """pyserial URL (socket://): a TCP bridge to the firmware's pty, as ser2net would be."""
    import os

    fw = FakeFirmware(delay=0.0)
    port = fw.start()
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    stop = threading.Event()

    def bridge():
        conn, _ = srv.accept()
        fd = os.open(port, os.O_RDWR | os.O_NOCTTY)
        import select
        while not stop.is_set():
            r, _, _ = select.select([conn, fd], [], [], 0.05)
            if conn in r:
                d = conn.recv(65536)
                if not d:
                    break
                os.write(fd, d)
            if fd in r:
                conn.sendall(os.read(fd, 65536))
        conn.close()
        os.close(fd)

    t = threading.Thread(target=bridge, daemon=True)
    t.start()
    lines = file_part(bundled_bellow, 500)
    try:
        with MarlinLink(f"socket://127.0.0.1:{srv.getsockname()[1]}", window=4) as link:
            link.open()
            link.run(lines, timeout=30)
        assert executed_file_lines(fw) == lines
    finally:
        stop.set()
        t.join(2)
        srv.close()
        fw.stop()


def test_port_that_does_not_exist():
    with pytest.raises(PrinterError, match="cannot open /dev/ttyNOPE"):
        MarlinLink("/dev/ttyNOPE").open()


def test_nobody_answering():
    import os
    import tty

    m, s = os.openpty()
    tty.setraw(s)
    try:
        with pytest.raises(PrinterError, match="no answer"):
            MarlinLink(os.ttyname(s), connect_timeout=0.5).open()
    finally:
        os.close(m)
        os.close(s)


def test_wait_with_lines_in_flight_resyncs_at_once():
    """`wait` (Marlin's NO_TIMEOUTS: the queue is empty) while a line is unacknowledged means its
    ok was lost: the link resyncs then and there instead of sitting out a long ok-timeout."""
    fw = FakeFirmware(delay=0.0, faults=Faults(drop_ok_rate=1.0))     # every ok is lost ...
    port = fw.start()
    try:
        with MarlinLink(port, ok_timeout=30.0) as link:
            fw.faults.drop_ok_rate = 0.0
            link.open()
            fw.faults.drop_ok_rate = 1.0
            job = link.submit(["G1 X1"])
            time.sleep(0.2)
            fw.faults.drop_ok_rate = 0.0                               # ... until the firmware says wait
            fw.say("wait")
            job.wait(5)
            assert link.stats.timeouts == 0 and link.stats.resyncs >= 1
            assert fw.numbered()[1:] == ["G1 X1"]
    finally:
        fw.stop()


def test_busy_firmware_during_a_resync_is_not_given_up_on():
    """N4 arrives corrupted while N3, a 1 s move, is queued: the resync probe waits behind the move.
    The firmware's busy lines keep the resync waiting instead of giving up after a few probes.
    (N1 is the link's M110; the 0.1 s dwell at N2 lets N3..N5 arrive together, as from a full window.)"""
    lines = ["G4 P100", "G91", "G1 X10 F600", "G1 X-1 F6000", "G1 X-1", "G1 X-1", "G90"]
    fw, link = run_lines(lines, {"delay": 0.0, "move_time_scale": 1.0, "busy_interval": 0.05,
                                 "faults": Faults(corrupt_at={5})}, window=4, ok_timeout=0.25, max_probes=3)
    assert link.stats.resyncs >= 1 and link.stats.busy >= 5
    assert executed_file_lines(fw) == lines
    assert fw.pos["X"] == pytest.approx(7.0)


def test_targeted_dropped_ok_recovers_by_probe():
    fw, link = run_lines([f"G1 X{i}" for i in range(10)], {"delay": 0.0, "faults": Faults(drop_ok_at={4})},
                         ok_timeout=0.1)
    assert link.stats.timeouts >= 1 and fw.counts["dropped_oks"] == 1
    assert executed_file_lines(fw) == [f"G1 X{i}" for i in range(10)]


@pytest.mark.filterwarnings("ignore::DeprecationWarning")     # pyserial's rfc2217 uses setDaemon()
def test_rfc2217_url_through_a_network_bridge(bundled_bellow):
    """pyserial URL (rfc2217://): pyserial's own RFC 2217 port manager serving the firmware's pty."""
    import serial
    import serial.rfc2217

    fw = FakeFirmware(delay=0.0)
    port = fw.start()
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    stop = threading.Event()

    def serve():
        conn, _ = srv.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        class PtySerial(serial.Serial):
            # a pty has no modem lines (TIOCMGET fails): report them idle, as a 3-wire USB bridge would
            cts = dsr = ri = cd = property(lambda self: False)

            def _update_rts_state(self):
                pass

            def _update_dtr_state(self):
                pass

            def _update_break_state(self):
                pass

        ser = PtySerial(port, 115200, timeout=0.05)
        lock = threading.Lock()

        class Conn:
            def write(self, data):
                with lock:
                    conn.sendall(data)

        pm = serial.rfc2217.PortManager(ser, Conn())

        def to_net():
            while not stop.is_set():
                data = ser.read(ser.in_waiting or 1)
                if data:
                    Conn().write(b"".join(pm.escape(data)))

        t = threading.Thread(target=to_net, daemon=True)
        t.start()
        conn.settimeout(0.1)
        while not stop.is_set():
            try:
                data = conn.recv(4096)
            except socket.timeout:
                continue
            if not data:
                break
            ser.write(b"".join(pm.filter(data)))
        stop.set()
        t.join(1)
        ser.close()
        conn.close()

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    lines = file_part(bundled_bellow, 300)
    try:
        with MarlinLink(f"rfc2217://127.0.0.1:{srv.getsockname()[1]}", window=4, ok_timeout=2.0) as link:
            link.open()
            link.run(lines, timeout=60)
        assert executed_file_lines(fw) == lines
    finally:
        stop.set()
        t.join(3)
        srv.close()
        fw.stop()


def test_a_host_bug_stops_the_print_instead_of_hanging(monkeypatch):
    fw = FakeFirmware(delay=0.0)
    port = fw.start()
    try:
        with MarlinLink(port, ok_timeout=0.5) as link:
            link.open()

            def boom(self):
                raise RuntimeError("boom")

            monkeypatch.setattr(MarlinLink, "_ack", boom)
            with pytest.raises(PrinterError, match="internal error.*boom"):
                link.run(["G1 X1", "G1 X2"], timeout=5)
    finally:
        fw.stop()


def test_a_failing_source_stops_the_print_with_its_reason():
    def source():
        yield "G1 X1"
        raise OSError("Input/output error")

    fw = FakeFirmware(delay=0.0)
    port = fw.start()
    try:
        with MarlinLink(port) as link:
            link.open()
            with pytest.raises(PrinterError, match="cannot read layer 3: OSError: Input/output error"):
                link.run(source(), timeout=5, name="layer 3")
    finally:
        fw.stop()
