"""The Printer port over the `[clp_hold]` Klipper extra, for one layer hold.

Every call runs on Moonraker's loop (the controller runs on the worker's).
G-code goes to the extra's `clp_hold/run` endpoint with the hold's id and
token: the held CLP_HOLD command runs it (it keeps Klipper's G-code queue, so
nothing else drives the head meanwhile) and answers with the result. Every
request is also the controller's word to the extra's watchdog. A block for a
hold that is gone (ended by a user's pause, the watchdog, a shutdown) fails
with PrinterError; the extra refuses it too.
"""
from __future__ import annotations

import asyncio
import re
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Awaitable, Callable

from ...control.ports import BedLimits, PrinterState
from ...errors import PrinterError
from .worker import on_host

if TYPE_CHECKING:  # pragma: no cover
    from .component import ClpKlipper

Requester = Callable[[str, dict], Awaitable[Any]]


def console_text(msg: str, limit: int = 300) -> str:
    """A message safe inside RESPOND MSG="...": Klipper cuts a line at `;`, and shlex needs
    balanced double quotes (single quotes are kept, as users quote names with them)."""
    s = str(msg).replace('"', "'")
    s = re.sub(r"[;\r\n]+", " ", s).strip()
    if s.count("'") % 2:
        s = s.replace("'", "`")
    return s[:limit] or "-"


def klippy_requester(server) -> Requester:
    """`await request(endpoint, params)` on a Klippy endpoint (e.g. clp_hold/run)."""
    kconn = server.lookup_component("klippy_connection", None)
    direct = getattr(kconn, "clp_request", None)      # the agent's websocket transport
    if direct is not None:
        return direct
    from moonraker.common import WebRequest           # inside Moonraker's process only

    async def request(endpoint: str, params: dict) -> Any:
        return await kconn.request(WebRequest(endpoint, params))

    return request


@dataclass(frozen=True)
class HoldRef:
    """One hold as the extra announced it."""

    hold: int
    token: str
    layer: int
    z: float
    file: str = ""
    seen_at: float = field(default_factory=time.monotonic)   # when the extra's call arrived

    def args(self, **more) -> dict:
        return {"hold": self.hold, "token": self.token, **more}


class HoldPrinter:
    def __init__(self, comp: "ClpKlipper", ref: HoldRef):
        self.comp = comp
        self.ref = ref
        self.hold = ref.hold
        self.layer = ref.layer
        self.sent: list[str] = []          # correction and pose blocks (the report's host log)
        self._bed: BedLimits | None = None

    # ---- helpers ------------------------------------------------------
    def _check(self) -> None:
        why = self.comp.hold_gone(self.hold)
        if why:
            raise PrinterError(f"hold {self.hold} of layer {self.layer} is no longer active: {why}")

    async def _request(self, endpoint: str, timeout: float | None, **params) -> Any:
        try:
            return await on_host(self.comp.loop, self.comp.klippy_request(endpoint, self.ref.args(**params)), timeout)
        except asyncio.TimeoutError:
            raise PrinterError(f"Klipper did not answer {endpoint} within {timeout:g} s") from None
        except Exception as exc:  # Moonraker's ServerError: the extra refused, or Klippy went away
            why = self.comp.hold_gone(self.hold)
            raise PrinterError(f"Klipper: {exc}" + (f" ({why})" if why else "")) from None

    async def _query(self, objects: dict) -> dict:
        try:
            return await on_host(self.comp.loop, self.comp.klippy_apis.query_objects(objects), 10.0)
        except Exception as exc:
            raise PrinterError(f"Klipper status query failed: {exc}") from None

    # ---- the port -----------------------------------------------------
    async def send(self, gcode: str, timeout: float) -> None:
        """One block (one whole pass: the lookahead never stops the head between pieces);
        M400 so that its answer means the moves are done, not only queued."""
        self._check()
        self.sent.append(gcode)
        await self._request("clp_hold/run", timeout, script=f"{gcode}\nM400")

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
        await self._request("clp_hold/keepalive", 10.0)

    async def notify(self, message: str) -> None:
        if self.comp.hold_gone(self.hold):
            await on_host(self.comp.loop, self.comp._console(message, error=True), 10.0)
            return
        await self._request("clp_hold/respond", 10.0, message=str(message), error=True)

    async def hand_to_user(self, reason: str) -> None:
        """Escalation `pause`: the hold ends with the user's own PAUSE (run by the extra right
        after it puts the head back over the layer end); nothing resumes it but the user."""
        self._check()
        self.comp.handed_over(self.hold, reason)
