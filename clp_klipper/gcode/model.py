"""The layer model: the one shared description of a print file.

This module holds only data types; `clp_klipper.gcode.index` builds them in one
pass over the file. Everything downstream (vision, control, hosts) reads these
types and never re-parses a file per layer.

Frames and units: millimetres in the G-code (bed) frame, the frame the
slicer's coordinates are in. Line numbers are 1-based (as editors show them);
byte offsets are 0-based, end-exclusive.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

BBox = tuple[float, float, float, float]  # xmin, ymin, xmax, ymax (mm)


@dataclass(frozen=True)
class MachineState:
    """Modal state of the machine at a point in the file (what a rewrite must restore)."""

    x: float | None = None
    y: float | None = None
    z: float | None = None
    e: float = 0.0                 # the E coordinate the firmware holds (absolute-E bookkeeping)
    f: float | None = None         # modal feedrate, mm/min
    absolute_xyz: bool = True      # G90 / G91
    absolute_e: bool = True        # M82 / M83 (G90/G91 also set E unless M83/M82 follows)
    e_mode_declared: bool = False  # the file said M82/M83 (or G90/G91) before this point
    fw_retracted: bool = False     # between G10 and G11
    fan: float | None = None       # last M106 S (0..255), None if never set


@dataclass
class Loop:
    """A closed external-perimeter loop of one layer (stitched from the slicer's pieces)."""

    points: np.ndarray             # (N, 2) float64, bed mm; closed: the last point connects to the first
    object: str | None = None      # object label (EXCLUDE_OBJECT_DEFINE / M486 / `; printing object`)
    source: str = "marked"         # "marked" (slicer feature type) or "geometry" (derived, no markers)
    closed: bool = True            # False when the pieces could not be stitched shut (reported, still usable)

    @property
    def area(self) -> float:
        """Signed area (mm^2, shoelace): > 0 counter-clockwise."""
        p = self.points
        if len(p) < 3:
            return 0.0
        x, y = p[:, 0], p[:, 1]
        return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


@dataclass
class Layer:
    """One printed layer."""

    index: int                     # 1-based, in print order (rafts included; see slicer_layer)
    z: float                       # mm
    height: float                  # mm (layer thickness)
    line_start: int                # first line of the layer (1-based, inclusive)
    line_end: int                  # last line of the layer (1-based, inclusive)
    byte_start: int                # offset of line_start
    byte_end: int                  # offset just past line_end's newline
    extrusion_mm: float            # filament length extruded by the layer's printing moves (retractions excluded)
    bbox: BBox | None              # of the layer's extruding moves
    objects: list[str] = field(default_factory=list)
    loops: list[Loop] = field(default_factory=list)
    time_s: float = 0.0            # estimated print time of the layer
    start_state: MachineState = field(default_factory=MachineState)   # state before line_start
    end_state: MachineState = field(default_factory=MachineState)     # state after line_end
    slicer_layer: int | None = None  # the slicer's own number (Cura `;LAYER:-2` for a raft), when given
    feedrates: tuple[float, float] | None = None  # min, max feedrate of extruding moves (mm/min)


@dataclass
class ObjectDef:
    name: str
    center: tuple[float, float] | None = None
    polygon: np.ndarray | None = None  # (N, 2) when EXCLUDE_OBJECT_DEFINE gave one


@dataclass(frozen=True)
class Placeholder:
    """A word the slicer left unexpanded, e.g. `Y{machine_depth}` in a custom end G-code."""

    line: int                      # 1-based
    word: str                      # the letter: "Y"
    text: str                      # the whole line
    layer: int | None              # the printed layer holding the line; None outside them (start/end G-code)

    def firmware_note(self) -> str:
        return (f"Marlin and Prusa-Firmware read {self.word} as 0 (a move to {self.word}0); "
                "Klipper stops at this line with an error and ends the print")


@dataclass
class PrintFile:
    """The indexed file. `data` holds the file's bytes (or an mmap of them)."""

    path: str | None
    data: bytes | memoryview
    slicer: str                    # e.g. "PrusaSlicer 2.5.0", "Cura 5.9.1", "unknown"
    dialect: str                   # "prusaslicer", "orca", "bambu", "cura", "simplify3d", "slic3r", "generic"
    e_mode: str                    # "relative" | "absolute" | "mixed" (as printed by the layers)
    layers: list[Layer]
    total_time_s: float
    line_count: int
    objects: dict[str, ObjectDef] = field(default_factory=dict)
    uses_arcs: bool = False        # G2/G3 present (Klipper needs [gcode_arcs])
    uses_fw_retract: bool = False  # G10/G11 present (Klipper needs [firmware_retraction])
    vase_mode: bool = False
    nozzle_diameter: float = 0.4
    filament_diameter: float = 1.75
    line_width: float | None = None  # external perimeter width when the file says it
    bed: BBox | None = None          # bed limits when the file says (e.g. PrusaSlicer bed_shape)
    prepared: bool = False           # carries clp prepare's hooks already
    warnings: list[str] = field(default_factory=list)
    placeholders: list[Placeholder] = field(default_factory=list)  # unexpanded slicer placeholders (indexed around)
    truncated: list[str] = field(default_factory=list)  # signs the file was cut short ([] for a whole file)
    # per layer: the feature and the object open at its first line (for reading one layer alone)
    feature_at_start: list[str | None] = field(default_factory=list)
    object_at_start: list[str | None] = field(default_factory=list)
    outer_features: list[str] = field(default_factory=list)  # feature names read as external perimeter

    def placeholders_in(self, first_line: int, last_line: int) -> list[Placeholder]:
        """The placeholders on lines first_line..last_line (1-based, inclusive)."""
        return [p for p in self.placeholders if first_line <= p.line <= last_line]

    def refuse_placeholders(self, layers, what: str) -> None:
        """A rewrite of these layers depends on their lines: refuse one that holds a placeholder."""
        from ..errors import GcodeError

        for lay in layers:
            bad = self.placeholders_in(lay.line_start, lay.line_end)
            if bad:
                p = bad[0]
                raise GcodeError(f"{what} needs layer {lay.index}, whose line {p.text!r} keeps an unexpanded slicer "
                                 f"placeholder ({p.word} has no value): fix the slicer's G-code and slice again",
                                 line=p.line, path=self.path)

    def layer(self, index: int) -> Layer:
        """Layer by its 1-based index; a clear error for one that does not exist."""
        from ..errors import GcodeError

        if not 1 <= index <= len(self.layers):
            raise GcodeError(f"no layer {index}: the file has {len(self.layers)} layers (1..{len(self.layers)})", path=self.path)
        return self.layers[index - 1]

    def layer_text(self, index: int) -> bytes:
        """The layer's lines, exactly as in the file (no re-parse)."""
        lay = self.layer(index)
        return bytes(self.data[lay.byte_start:lay.byte_end])
