"""The one G-code machine model (gcode/machine.py): each firmware flavour pinned by sequences
whose results differ between flavours. The expected figures are read from the firmware
sources (Marlin 2 set_relative_mode, Prusa-Firmware Marlin_main.cpp cases 90/91 and
gcode_G92, Klipper gcode_move.py / gcode_arcs.py), not from this model."""
from __future__ import annotations

import math

import pytest

from clp_klipper.gcode import machine as mm
from clp_klipper.gcode.machine import KLIPPER, MARLIN2, PRUSA, Machine, Refused
from clp_klipper.gcode.model import MachineState


def run(flavour, lines: str) -> Machine:
    m = Machine(flavour=flavour)
    for ln in lines.strip().splitlines():
        m.apply(ln)
    return m


# ---------------------------------------------------------------- G90/G91 and the E mode
SEQUENCES = [
    # M83, then G90: Marlin 2's G90 makes E absolute again; Prusa-Firmware and Klipper keep M83
    ("M83\nG90\nG1 X1 E1\nG1 X2 E1", {"marlin2": (1.0, True), "prusa": (2.0, False), "klipper": (2.0, False)}),
    # G91 over M82: Marlin 2 and Klipper read E relative; Prusa-Firmware leaves E absolute
    ("M82\nG91\nG1 E1\nG1 E1", {"marlin2": (2.0, False), "prusa": (1.0, True), "klipper": (2.0, False)}),
    # G91 then M82: M82 wins on Marlin 2 and Prusa-Firmware; Klipper keeps E relative while G91 holds
    ("G91\nM82\nG1 E1\nG1 E1", {"marlin2": (1.0, True), "prusa": (1.0, True), "klipper": (2.0, False)}),
    # G91 ... G90 back: all three read E absolute again (M82 was never undone except by Marlin 2's G91)
    ("M82\nG91\nG1 E1\nG90\nG1 E5", {"marlin2": (5.0, True), "prusa": (5.0, True), "klipper": (5.0, True)}),
]


@pytest.mark.parametrize("text,want", SEQUENCES)
@pytest.mark.parametrize("fl", [MARLIN2, PRUSA, KLIPPER], ids=lambda f: f.name)
def test_e_mode_per_flavour(fl, text, want):
    m = run(fl, text)
    assert (m.e, m.abs_e) == want[fl.name]


def test_the_three_flavours_all_differ_somewhere():
    results = {fl.name: tuple(run(fl, s).e for s, _ in SEQUENCES) for fl in (MARLIN2, PRUSA, KLIPPER)}
    assert len(set(results.values())) == 3


def test_g91_moves_xyz_relative_in_every_flavour():
    for fl in (MARLIN2, PRUSA, KLIPPER):
        m = run(fl, "G90\nG1 X10 Y10 Z1\nG91\nG1 X-2.5 Y+1 Z0.2\nG90\nG1 X5")
        assert (m.x, m.y, m.z) == pytest.approx((5.0, 11.0, 1.2))


def test_the_flavour_table_is_data():
    assert MARLIN2.after("G90", False, True) == (True, False)
    assert PRUSA.after("G90", False, True) == (True, True)
    assert KLIPPER.after("G91", True, False) == (False, False) and not KLIPPER.e_absolute(False, False)
    assert MARLIN2.declares_e("G90") and not PRUSA.declares_e("G90") and KLIPPER.declares_e("M83")
    assert mm.flavour("Prusa") is PRUSA and mm.INDEX_FLAVOUR is MARLIN2
    with pytest.raises(ValueError, match="one of marlin2, prusa, klipper"):
        mm.flavour("reprap")


# ---------------------------------------------------------------- G92
def test_g92_with_words_sets_and_records_the_shift():
    for fl in (MARLIN2, PRUSA, KLIPPER):
        m = run(fl, "G1 X10 Y20 Z0.3 E5\nG92 E0\nG1 X11 E0.5\nG92 X0")
        assert m.e == 0.5 and m.x == 0.0 and m.y == 20.0
        assert m.shift == pytest.approx([11.0, 0.0, 0.0, 5.0])


def test_g92_without_words_zeroes_only_on_klipper():
    text = "G1 X10 Y20 Z0.3 E5\nG92"
    assert run(KLIPPER, text).pos + (run(KLIPPER, text).e,) == (0.0, 0.0, 0.0, 0.0)
    for fl in (MARLIN2, PRUSA):
        m = run(fl, text)
        assert m.pos + (m.e,) == (10.0, 20.0, 0.3, 5.0)


# ---------------------------------------------------------------- words
def test_words_signs_exponents_lower_case():
    m = Machine()
    step = m.apply("g1 x+1.5e1 Y-2.5E-1 z.3 e+.5 f1.8E3 ; comment X99")
    assert (m.x, m.y, m.z, m.e, m.f) == pytest.approx((15.0, -0.25, 0.3, 0.5, 1800.0))
    assert step.de == pytest.approx(0.5)
    assert Machine().apply("N12 G1X10Y5*57").end == (10.0, 5.0, None)
    assert Machine().apply("; only a comment") is None and Machine().apply("") is None


def test_relative_from_unknown_stays_unknown():
    m = run(MARLIN2, "G91\nG1 X5 Y5")
    assert m.pos == (None, None, None)
    m = run(MARLIN2, "G28\nG91\nG1 X5")
    assert m.pos == (5.0, 0.0, 0.0)
    assert run(MARLIN2, "G1 X3 Y4 Z5\nG28 Z").pos == (3.0, 4.0, 0.0)


# ---------------------------------------------------------------- arcs
def test_arc_end_points_ij_and_r():
    m = run(MARLIN2, "G1 X10 Y0 Z0.2 F1200")
    st = m.apply("G3 X0 Y10 I-10 J0 E1")          # quarter circle around the origin
    assert st.end == (0.0, 10.0, 0.2) and st.centre == pytest.approx((0.0, 0.0))
    assert mm.arc_length(st.start, st.end, st.centre, cw=False) == pytest.approx(math.pi * 5)
    m = run(MARLIN2, "G1 X10 Y0 F1200")
    st = m.apply("G2 X0 Y10 R10")                  # R > 0 the short way, clockwise: centre (10, 10)
    assert st.centre == pytest.approx((10.0, 10.0))
    st = run(MARLIN2, "G1 X10 Y0").apply("G2 X0 Y10 R-10")   # R < 0 the long way
    assert st.centre == pytest.approx((0.0, 0.0))
    m = run(PRUSA, "G1 X10 Y0\nG91")                # relative end point, absolute I/J offsets
    st = m.apply("G3 X-10 Y10 I-10 J0")
    assert st.end == (0.0, 10.0, None)


def test_klipper_refuses_what_its_gcode_arcs_refuses():
    with pytest.raises(Refused, match="relative move mode"):
        run(KLIPPER, "G1 X10 Y0\nG91\nG2 X1 Y1 I1 J0")
    with pytest.raises(Refused, match="R moves"):
        run(KLIPPER, "G1 X10 Y0\nG2 X0 Y10 R10")
    with pytest.raises(Refused, match="requires IJ"):
        run(KLIPPER, "G1 X10 Y0\nG2 X0 Y10")
    m = run(KLIPPER, "G1 X10 Y0")
    with pytest.raises(Refused):
        m.apply("G2 X0 Y10 R10")
    assert m.pos == (10.0, 0.0, None)               # the machine did not move
    assert run(MARLIN2, "G1 X10 Y0\nG91\nG2 X1 Y1 I1 J0").pos == (11.0, 1.0, None)


# ---------------------------------------------------------------- G10/G11, fan, states
def test_firmware_retraction_state():
    m = Machine()
    assert m.apply("G10").fw == "retract" and m.retracted
    assert m.apply("G10").fw is None                 # already retracted: nothing
    assert m.apply("G10 L2 P1 X0").fw is None and m.retracted    # a work-offset G10 is not a retraction
    assert m.apply("G11").fw == "unretract" and not m.retracted


def test_fan_and_state_round_trip():
    m = run(PRUSA, "M106 S128\nM106 P1 S10\nG1 X1 Y2 Z3 F600\nM83")
    assert m.fan == 128.0
    st = m.state()
    assert isinstance(st, MachineState) and (st.x, st.f, st.absolute_e, st.e_mode_declared) == (1.0, 600.0, False, True)
    back = Machine.from_state(st, PRUSA)
    assert (back.pos, back.m83, back.fan) == (m.pos, True, 128.0)
    assert run(PRUSA, "M106\nM107").fan == 0.0 and run(PRUSA, "M106").fan == 255.0


# ---------------------------------------------------------------- the readers use it
def test_the_mk3s_host_follows_prusa_firmware_and_parks_an_m82_file_with_a_relative_retraction():
    """The Marlin streamer's state is the prusa flavour; its park/resume/stop draw filament back
    with M83 as well as G91, since G91 leaves an M82 file's E absolute on Prusa-Firmware. Run on
    the fake firmware (its own, independent model of the same rule)."""
    from clp_klipper.control.ports import BedLimits
    from clp_klipper.hosts.marlin.fakefw import FakeFirmware
    from clp_klipper.hosts.marlin.host import Modal, SafeMoves, pause_gcode, resume_gcode, stop_gcode

    m = Modal()
    assert m.flavour is PRUSA
    for c in ("G90", "M82", "G1 X50 Y50 Z2 E100 F1800", "G91", "G1 E1"):
        m.feed(c)
    assert m.e == 1.0 and m.abs_e and not m.abs_xyz      # G91 left E absolute: "E1" went to E=1
    m.feed("G90")
    m.feed("G1 E100")
    fw = FakeFirmware()
    fw.pos.update(X=50.0, Y=50.0, Z=2.0, E=100.0)
    bed = BedLimits(0, 0, 250, 210, 210)
    for make, want in ((pause_gcode, 99.0), (resume_gcode, 100.0)):
        for c in make(m, bed, SafeMoves()):
            fw._run(c)
        assert fw.pos["E"] == pytest.approx(want)        # 1 mm back, 1 mm forward: not to E=-1
        assert fw.abs_e and fw.abs_xyz                   # the file's M82/G90 back
    for c in stop_gcode(m, bed, SafeMoves()):
        fw._run(c)
    assert fw.pos["E"] == pytest.approx(98.0)


def test_sim_and_iron_read_with_the_index_flavour():
    from clp_klipper.hosts.sim import SimMachine
    from clp_klipper.hosts.marlin.host import Modal

    assert SimMachine().flavour is mm.INDEX_FLAVOUR
    sim = SimMachine()
    motion = sim.run("G1 X10 Y0 F600\nG3 X0 Y10 R10 E1\nG4 P500")
    assert motion.lines == 3 and motion.dwell_s == 0.5 and len(motion.segments) == 1
    assert motion.plain_s == pytest.approx((10 + math.pi * 5) / 10.0)   # the R arc's length, not its chord
    copy_of = __import__("copy").copy
    a = Modal()
    a.feed("G1 X1 E5")
    b = copy_of(a)
    a.feed("G92 E0")
    assert b.e == 5.0 and b.shift == [0.0, 0.0, 0.0, 0.0] and a.shift[3] == 5.0


def _m83_then_g90_file() -> bytes:
    lines = ["M83", "G28", "G90", "G1 Z0.2 F600"]
    for k in range(3):
        z = 0.2 * (k + 1)
        lines += [";LAYER_CHANGE", f";Z:{z:.1f}", f"G1 Z{z:.1f} F600", "G1 X10 Y10 F3000", "G90",
                  ";TYPE:External perimeter", "G1 X20 Y10 E1 F1200", "G1 X20 Y20 E1", "G1 X10 Y20 E1", "G1 X10 Y10 E1"]
    return ("\n".join(lines) + "\n").encode()


def test_the_index_takes_its_mode_rules_from_the_flavour_table():
    """A file that says M83 once and G90 in every layer: Marlin 2 reads absolute E from the first
    G90 on (one layer of 1 mm), Prusa-Firmware and Klipper relative E (three layers of 4 mm)."""
    from clp_klipper.gcode.index import Indexer, index_bytes

    data = _m83_then_g90_file()
    got = {}
    for fl in (MARLIN2, PRUSA, KLIPPER):
        pf = Indexer(data, None, flavour=fl).run()
        got[fl.name] = [round(L.extrusion_mm, 3) for L in pf.layers]
    assert got == {"marlin2": [1.0], "prusa": [4.0, 4.0, 4.0], "klipper": [4.0, 4.0, 4.0]}
    assert [round(L.extrusion_mm, 3) for L in index_bytes(data).layers] == got[mm.INDEX_FLAVOUR.name]


def test_the_index_reads_a_bare_g92_as_its_flavour_does():
    from clp_klipper.gcode.index import Indexer

    lines = ["G90", "M82", "G28", "G1 Z0.2 F600", ";LAYER_CHANGE", ";Z:0.2", "G1 X10 Y10 F3000", "G1 X20 Y10 E5 F1200",
             "G92", "G1 X20 Y20 E6", "G1 X10 Y20 E7"]
    data = ("\n".join(lines) + "\n").encode()
    e = {fl.name: round(Indexer(data, None, flavour=fl).run().layers[0].extrusion_mm, 3) for fl in (MARLIN2, PRUSA, KLIPPER)}
    assert e == {"marlin2": 7.0, "prusa": 7.0, "klipper": 12.0}     # Klipper: E back to 0, then 6 and 1 more


# ---------------------------------------------------------------- against Klipper's own code
def _klipper_gcode_move():
    """Klipper's real GCodeMove (klippy/extras/gcode_move.py of the stack's Klipper), loaded from
    its file. Only the printer object around it is a stand-in (no toolhead: moves are recorded,
    not run); every G-code rule it applies is Klipper's code."""
    import importlib.util

    from stack import stack_root

    found = list((stack_root() / "klippy" / "lib").glob("python3*/site-packages/klippy/extras/gcode_move.py"))
    if not found:
        pytest.skip("no Klipper in the stack (./run setup installs it)")
    spec = importlib.util.spec_from_file_location("klipper_gcode_move", found[0])
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    from collections import namedtuple

    class Gcode:
        Coord = namedtuple("Coord", ("x", "y", "z", "e"))
        handlers: dict = {}

        def register_command(self, cmd, func, *a, **k):
            self.handlers[cmd] = func

        def respond_info(self, *a):
            pass

        respond_raw = respond_info

    class Printer:
        gcode = Gcode()

        def register_event_handler(self, *a):
            pass

        def lookup_object(self, name, default=None):
            return self.gcode

    class Config:
        def get_printer(self):
            return Printer()

    gm = mod.GCodeMove(Config())
    gm.move_with_transform = lambda pos, speed: None
    return gm, Printer.gcode.handlers


class _Cmd:
    """What Klipper's GCodeCommand gives a handler: the upper-case words as text."""

    def __init__(self, params: dict[str, str]):
        self.params = params

    def get_command_parameters(self):
        return self.params

    def get_float(self, name, default=None, **limits):
        v = self.params.get(name)
        return default if v is None else float(v)

    def get_commandline(self):
        return " ".join(f"{k}{v}" for k, v in self.params.items())


def _on_klipper(text: str) -> tuple[float, float, float, float]:
    gm, handlers = _klipper_gcode_move()
    for ln in text.strip().splitlines():
        parts = ln.split()
        handlers[parts[0]](_Cmd({p[0]: p[1:] for p in parts[1:]}))
    return tuple(gm._get_gcode_position())


KLIPPER_SEQUENCES = [s for s, _ in SEQUENCES] + [
    "G1 X10 Y20 Z0.3 E5\nG92",
    "G1 X10 Y20 Z0.3 E5\nG92 E0\nG1 X11 E0.5\nG92 X0",
    "M83\nG1 E1\nG91\nG1 X5 E1\nM82\nG1 E1\nG90\nG1 E7",
]


@pytest.mark.parametrize("text", KLIPPER_SEQUENCES)
def test_the_klipper_flavour_matches_klippers_gcode_move(text):
    want = _on_klipper(text)
    m = run(KLIPPER, "G1 X0 Y0 Z0\n" + text)      # Klipper's position starts known (0, 0, 0)
    assert (m.x, m.y, m.z, m.e) == pytest.approx(want)


def test_ironing_reads_layers_through_the_machine():
    """layer_ops follows the machine from the layer's start state (relative E, the position the
    travel left); a G10 with L/P words is no retraction but a dropped command."""
    from clp_klipper.gcode.index import index_bytes
    from clp_klipper.gcode.iron import layer_ops

    lines = ["G90", "M83", "G28", "G1 Z0.2 F600", ";LAYER_CHANGE", ";Z:0.2", "G1 X10 Y10 F3000",
             ";TYPE:External perimeter", "G1 X20 Y10 E1 F1200", "G10", "G10 L2 P1 X0", "G11", "G1 X20 Y20 E1",
             "G1 X10 Y20 E1", "G1 X10 Y10 E1", ";LAYER_CHANGE", ";Z:0.4", "G1 Z0.4 F600", "G1 X20 Y10 E1 F1200",
             "G1 X20 Y20 E1", "G1 X10 Y20 E1", "G1 X10 Y10 E1"]
    pf = index_bytes(("\n".join(lines) + "\n").encode())
    ops, dropped = layer_ops(pf, pf.layers[0])
    kinds = [o.kind for o in ops if o.kind != "feature"]
    assert kinds.count("fw_retract") == 1 and kinds.count("fw_unretract") == 1 and "G10" in dropped
    prints = [o for o in ops if o.kind == "print"]
    assert len(prints) == 4 and sum(o.e for o in prints) == pytest.approx(4.0)
    assert prints[0].start == (10.0, 10.0, 0.2) and prints[-1].end == (10.0, 10.0, 0.2)
