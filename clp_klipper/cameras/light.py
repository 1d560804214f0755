"""Light around each capture: the same lighting every layer, as the paper's enclosure made it."""
from __future__ import annotations

import asyncio
import time

import numpy as np

from ..ports import Camera, Printer


class LitCamera:
    """Wraps a Camera: runs `light_on_gcode`, waits `settle_s`, captures, runs `light_off_gcode`
    (also when the capture fails, so a light is never left on)."""

    def __init__(self, camera: Camera, printer: Printer, on_gcode: str = "", off_gcode: str = "",
                 settle_s: float = 0.0, gcode_timeout: float = 10.0):
        self.camera = camera
        self.printer = printer
        self.on_gcode = on_gcode.strip()
        self.off_gcode = off_gcode.strip()
        self.settle_s = max(0.0, settle_s)
        self.gcode_timeout = gcode_timeout
        self.name = getattr(camera, "name", "camera")

    async def capture(self, after: float, timeout: float | None = None) -> np.ndarray:
        if self.on_gcode:
            await self.printer.send(self.on_gcode, timeout=self.gcode_timeout)
            after = max(after, time.monotonic() + self.settle_s)
        try:
            return await self.camera.capture(after, timeout)
        finally:
            if self.off_gcode:
                await asyncio.shield(self.printer.send(self.off_gcode, timeout=self.gcode_timeout))

    async def close(self) -> None:
        close = getattr(self.camera, "close", None)
        if close:
            await close()
