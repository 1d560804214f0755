"""The Printer port over Moonraker's klippy_apis, for one layer hold.

Every call runs on Moonraker's loop (the controller runs on the worker's);
every G-code block is preceded by the hold's watchdog re-arm, so a long
ironing pass is never cut short by the watchdog, and a block for a hold
that is gone (released by the watchdog, taken over by the user) fails with
PrinterError instead of moving the head of a running print.
"""
from __future__ import annotations

import asyncio
import re
from typing import TYPE_CHECKING

from ...control.ports import BedLimits, PrinterState
from ...errors import PrinterError
from .worker import on_host

if TYPE_CHECKING:  # pragma: no cover
    from .component import ClpKlipper


def console_text(msg: str, limit: int = 300) -> str:
    """A message safe inside RESPOND MSG="..." (Klipper cuts a line at ; and #, shlex needs balanced quotes)."""
    s = re.sub(r"[\"';#\r\n]+", " ", str(msg)).strip()
    return s[:limit] or "-"


class HoldPrinter:
    def __init__(self, comp: "ClpKlipper", hold: int, layer: int):
        self.comp = comp
        self.hold = hold
        self.layer = layer
        self.sent: list[str] = []          # correction and pose blocks (the report's host log)
        self._bed: BedLimits | None = None

    # ---- helpers ------------------------------------------------------
    def _check(self) -> None:
        why = self.comp.hold_gone(self.hold)
        if why:
            raise PrinterError(f"hold {self.hold} of layer {self.layer} is no longer active: {why}")

    async def _gcode(self, script: str, timeout: float) -> None:
        try:
            await on_host(self.comp.loop, self.comp.klippy_apis.run_gcode(script), timeout)
        except asyncio.TimeoutError:
            raise PrinterError(f"Klipper did not finish the G-code within {timeout:g} s") from None
        except PrinterError:
            raise
        except Exception as exc:  # Moonraker's ServerError: Klipper refused or disconnected
            raise PrinterError(f"Klipper: {exc}") from None

    async def _query(self, objects: dict) -> dict:
        try:
            return await on_host(self.comp.loop, self.comp.klippy_apis.query_objects(objects), 10.0)
        except Exception as exc:
            raise PrinterError(f"Klipper status query failed: {exc}") from None

    # ---- the port -----------------------------------------------------
    async def send(self, gcode: str, timeout: float) -> None:
        self._check()
        self.sent.append(gcode)
        await self._gcode(f"_CLP_KEEPALIVE HOLD={self.hold}\n{gcode}\nM400", timeout)

    async def state(self) -> PrinterState:
        st = await self._query({"gcode_move": ["gcode_position"], "print_stats": ["state"]})
        pos = st.get("gcode_move", {}).get("gcode_position") or [0.0, 0.0, 0.0, 0.0]
        why = self.comp.hold_gone(self.hold)
        return PrinterState(position=(float(pos[0]), float(pos[1]), float(pos[2])),
                            state="held" if not why else st.get("print_stats", {}).get("state", "printing"),
                            held_by_us=not why, hold_id=str(self.hold), message=why or "")

    async def bed_limits(self) -> BedLimits:
        if self._bed is None:
            st = await self._query({"toolhead": ["axis_minimum", "axis_maximum"]})
            lo = st["toolhead"]["axis_minimum"]
            hi = st["toolhead"]["axis_maximum"]
            self._bed = BedLimits(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), float(hi[2]))
        return self._bed

    async def excluded_objects(self) -> set[str]:
        if "exclude_object" not in self.comp.klippy_objects:
            return set()
        st = await self._query({"exclude_object": ["excluded_objects"]})
        names = set(st.get("exclude_object", {}).get("excluded_objects") or [])
        return self._file_names(names)

    def _file_names(self, klipper_names: set[str]) -> set[str]:
        """Klipper upper-cases object names (EXCLUDE_OBJECT_START NAME=cube_1 -> CUBE_1): give the
        controller the names the file's index uses, so the excluded loops really drop out."""
        from ...gcode.iron import norm_object
        sess = getattr(self.comp, "hold_session", None) or getattr(self.comp, "session", None)
        pf = getattr(sess, "pf", None)
        if not klipper_names or pf is None:
            return klipper_names
        wanted = {norm_object(n) for n in klipper_names}
        ours = set(pf.objects) | {lp.object for lay in pf.layers for lp in lay.loops if lp.object}
        return klipper_names | {n for n in ours if norm_object(n) in wanted}

    async def keepalive(self) -> None:
        self._check()
        await self._gcode(f"_CLP_KEEPALIVE HOLD={self.hold}", 10.0)

    async def notify(self, message: str) -> None:
        await self._gcode(f'RESPOND TYPE=error MSG="{console_text(message)}"', 10.0)

    async def hand_to_user(self, reason: str) -> None:
        self._check()
        await self._gcode(f'_CLP_HAND_OVER HOLD={self.hold} REASON="{console_text(reason, 200)}"', 60.0)
        self.comp.handed_over(self.hold, reason)
