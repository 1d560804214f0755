"""The Printer port over the `[clp_hold]` Klipper extra, served for the image worker.

The controller runs in the image worker (child.py); its Printer port sends each
call here (`serve_port`), on Moonraker's loop. G-code goes to the extra's
`clp_hold/run` endpoint with the hold's id and token: the held CLP_HOLD command
runs it (it keeps Klipper's G-code queue, so nothing else drives the head
meanwhile) and answers with the result. Every request is also the controller's
word to the extra's watchdog. A block for a hold that is gone (ended by a user's
pause, the watchdog, a shutdown) fails with PrinterError; the extra refuses it too.
Plain data both ways (no numpy in Moonraker's process).
"""
from __future__ import annotations

import asyncio
import re
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Awaitable, Callable

from ...errors import PrinterError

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


async def serve_port(comp: "ClpKlipper", hold: int, op: str, args: dict) -> Any:
    """One Printer call of the worker's controller for `hold`, answered as plain data."""
    ref = comp.hs.active
    if ref is None or ref.hold != hold:
        why = comp.hold_gone(hold) or "the hold ended"
        if op == "notify":
            await comp.console(str(args.get("message", "")), error=True)
            return None
        if op in ("state", "bed_limits", "excluded_objects"):
            ref = None                                  # a query still answers
        else:
            raise PrinterError(f"hold {hold} is no longer active: {why}")
    fn = _PORT.get(op)
    if fn is None:
        raise PrinterError(f"no printer call {op!r}")
    return await fn(comp, ref, hold, **args)


def _check(comp: "ClpKlipper", ref: HoldRef) -> None:
    why = comp.hold_gone(ref.hold)
    if why:
        raise PrinterError(f"hold {ref.hold} of layer {ref.layer} is no longer active: {why}")


async def _request(comp: "ClpKlipper", ref: HoldRef, endpoint: str, timeout: float | None, **params) -> Any:
    try:
        aw = comp.klippy_request(endpoint, ref.args(**params))
        return await (aw if timeout is None else asyncio.wait_for(aw, timeout))
    except asyncio.TimeoutError:
        raise PrinterError(f"Klipper did not answer {endpoint} within {timeout:g} s") from None
    except Exception as exc:  # Moonraker's ServerError: the extra refused, or Klippy went away
        why = comp.hold_gone(ref.hold)
        raise PrinterError(f"Klipper: {exc}" + (f" ({why})" if why else "")) from None


async def _query(comp: "ClpKlipper", objects: dict) -> dict:
    try:
        return await asyncio.wait_for(comp.klippy_apis.query_objects(objects), 10.0)
    except Exception as exc:
        raise PrinterError(f"Klipper status query failed: {exc}") from None


async def _send(comp, ref, hold, gcode: str, timeout: float) -> dict:
    """One block (one whole pass: the lookahead never stops the head between pieces);
    M400 so that its answer means the moves are done, not only queued. The answer has
    where the block left the head (the extra reads it as the block ends)."""
    _check(comp, ref)
    res = await _request(comp, ref, "clp_hold/run", timeout, script=f"{gcode}\nM400")
    pos = (res or {}).get("position") if isinstance(res, dict) else None
    return {"position": [float(v) for v in pos[:3]]} if pos else {}


async def hold_state(comp: "ClpKlipper", ref: HoldRef) -> dict | None:
    """The head's position once the hold took it, and Klipper's excluded objects, from the
    extra at once: {"position": [x, y, z], "excluded_objects": [...]}; None when the hold
    is not ours (or the extra is older and has no clp_hold/state)."""
    if ref is None or comp.hold_gone(ref.hold) or getattr(comp, "hold_state_missing", False):
        return None
    try:
        st = await _request(comp, ref, "clp_hold/state", 10.0)
    except PrinterError as exc:
        if "clp_hold/state" in str(exc) or "not found" in str(exc).lower():
            comp.hold_state_missing = True          # an older extra: Klipper's status queries then
        return None
    if not isinstance(st, dict) or not st.get("active") or not st.get("position"):
        return None
    return {"position": [float(v) for v in st["position"][:3]],
            "excluded_objects": list(st.get("excluded_objects") or [])}


async def _state(comp, ref, hold) -> dict:
    held = await hold_state(comp, ref) if ref is not None else None
    if held is not None:
        # not objects/query: Klippy answers that on its next status tick (up to 0.25 s later)
        return {"position": held["position"], "state": "held", "held_by_us": True, "hold_id": str(hold), "message": ""}
    st = await _query(comp, {"gcode_move": ["gcode_position"], "print_stats": ["state"]})
    pos = st.get("gcode_move", {}).get("gcode_position") or [0.0, 0.0, 0.0, 0.0]
    why = comp.hold_gone(hold)
    return {"position": [float(pos[0]), float(pos[1]), float(pos[2])],
            "state": "held" if not why else st.get("print_stats", {}).get("state", "printing"),
            "held_by_us": not why, "hold_id": str(hold), "message": why or ""}


async def _bed_limits(comp, ref, hold) -> list[float]:
    st = await _query(comp, {"toolhead": ["axis_minimum", "axis_maximum"]})
    lo, hi = st["toolhead"]["axis_minimum"], st["toolhead"]["axis_maximum"]
    return [float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), float(hi[2])]


async def _excluded_objects(comp, ref, hold) -> list[str]:
    """Klipper's names (upper-cased); the worker maps them onto the file's own."""
    if "exclude_object" not in comp.klippy_objects:
        return []
    held = await hold_state(comp, ref) if ref is not None else None
    if held is not None:
        return held["excluded_objects"]
    st = await _query(comp, {"exclude_object": ["excluded_objects"]})
    return list(st.get("exclude_object", {}).get("excluded_objects") or [])


async def _keepalive(comp, ref, hold) -> None:
    _check(comp, ref)
    await _request(comp, ref, "clp_hold/keepalive", 10.0)


async def _notify(comp, ref, hold, message: str) -> None:
    message = str(message)
    if message[:4].lower() == "clp:":       # the extra and the console add their own "clp:"
        message = message[4:].lstrip()
    if comp.hold_gone(hold):
        await comp.console(message, error=True)
        return
    await _request(comp, ref, "clp_hold/respond", 10.0, message=message, error=True)


async def _hand_to_user(comp, ref, hold, reason: str) -> None:
    """Escalation `pause`: the hold ends with the user's own PAUSE (run by the extra right
    after it puts the head back over the layer end); nothing resumes it but the user."""
    _check(comp, ref)
    comp.handed_over(hold, reason)


_PORT = {"send": _send, "state": _state, "bed_limits": _bed_limits, "excluded_objects": _excluded_objects,
         "keepalive": _keepalive, "notify": _notify, "hand_to_user": _hand_to_user}
