"""The controller's two ports. Every host (simulator, Klipper in-process,
Moonraker agent, Marlin serial) implements these and nothing else; the
controller never knows which host it drives.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from .gcode.model import BBox


@dataclass
class PrinterState:
    position: tuple[float, float, float]      # nozzle X, Y, Z in the G-code frame
    state: str = "printing"                   # "printing" | "paused" | "held" | "cancelled" | "error" | "complete"
    held_by_us: bool = False                  # the print is waiting on this controller (a layer hold)
    hold_id: str | None = None
    message: str = ""


@dataclass
class BedLimits:
    xmin: float = 0.0
    ymin: float = 0.0
    xmax: float = 250.0
    ymax: float = 210.0
    zmax: float = 210.0

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return self.xmin + margin <= x <= self.xmax - margin and self.ymin + margin <= y <= self.ymax - margin

    def as_bbox(self) -> BBox:
        return (self.xmin, self.ymin, self.xmax, self.ymax)


@runtime_checkable
class Printer(Protocol):
    async def send(self, gcode: str, timeout: float) -> None:
        """Run G-code (one or more lines) and return when the printer has *executed* it
        (moves finished, like M400). Raise PrinterError on refusal, disconnect or timeout."""

    async def state(self) -> PrinterState:
        """Position and state right now."""

    async def bed_limits(self) -> BedLimits:
        ...

    async def excluded_objects(self) -> set[str]:
        """Object names excluded so far (EXCLUDE_OBJECT / M486)."""

    async def keepalive(self) -> None:
        """Re-arm any hold watchdog (called between steps of a long correction). No-op where none exists."""

    async def notify(self, message: str) -> None:
        """Show a short line to the user (Klipper console RESPOND, Marlin M117/log, simulator log)."""

    async def hand_to_user(self, reason: str) -> None:
        """Escalation `pause`: run the user's own PAUSE (their parking) and make sure nothing
        resumes this hold automatically; the user resumes. Host-specific."""


@runtime_checkable
class Camera(Protocol):
    async def capture(self, after: float, timeout: float) -> np.ndarray:
        """A fresh BGR frame exposed no earlier than `after` (time.monotonic()), never a stale
        buffered one. Raise CameraError when it returns nothing or times out."""


@dataclass
class LayerContext:
    """What a host knows about the layer it hands to the controller."""

    index: int
    z: float
    bbox: BBox | None = None
    hold_id: str | None = None
    extra: dict = field(default_factory=dict)
