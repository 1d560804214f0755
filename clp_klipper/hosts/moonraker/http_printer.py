"""The Printer port over Moonraker's HTTP API, for command-line tools (`clp calibrate extrinsics capture`).

No hold and no component: G-code goes to `POST /printer/gcode/script` (it answers
once Klipper has run the script; the `M400` that `send` appends makes that "once
the moves have finished"), states come from `GET /printer/objects/query`. Every
failure is a PrinterError whose message says what to check (the address, the
authorisation, Klipper's own refusal).

Ownership: `send` refuses while a print is running or paused (Klipper's
print_stats), so a tool that tours the head never moves it under someone's print.
"""
from __future__ import annotations

import asyncio
import json
from typing import Any

import aiohttp

from ...errors import PrinterError
from ...ports import BedLimits, PrinterState
from .printer import console_text

BUSY = ("printing", "paused")   # Klipper print_stats states in which the print owns the toolhead


class MoonrakerHttpPrinter:
    """`async with MoonrakerHttpPrinter(url) as printer:` ... the controller's Printer port."""

    def __init__(self, url: str, *, api_key: str | None = None, query_timeout: float = 10.0):
        self.url = url.rstrip("/")
        self.api_key = api_key
        self.query_timeout = query_timeout
        self._session: aiohttp.ClientSession | None = None

    async def __aenter__(self) -> "MoonrakerHttpPrinter":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def close(self) -> None:
        if self._session is not None:
            await self._session.close()
            self._session = None

    # ---- transport -----------------------------------------------------

    async def request(self, method: str, path: str, body: dict | None = None, timeout: float | None = None) -> Any:
        """One API call -> its `result`; PrinterError with a message the user can act on."""
        if self._session is None:
            self._session = aiohttp.ClientSession(headers={"X-Api-Key": self.api_key} if self.api_key else None)
        t = aiohttp.ClientTimeout(total=timeout or self.query_timeout)
        try:
            async with self._session.request(method, self.url + path, json=body, timeout=t) as resp:
                text = (await resp.read()).decode("utf-8", "replace")
                status = resp.status
        except asyncio.TimeoutError:
            raise PrinterError(f"Moonraker at {self.url} did not answer {path.split('?')[0]} within "
                               f"{timeout or self.query_timeout:g} s") from None
        except aiohttp.InvalidURL:
            raise PrinterError(f"{self.url} is not a URL: give Moonraker's address, e.g. http://127.0.0.1:7125") from None
        except (aiohttp.ClientError, OSError) as exc:
            raise PrinterError(f"cannot reach Moonraker at {self.url}: {exc} (is it running? check the address "
                               "and port, e.g. http://127.0.0.1:7125)") from None
        if status in (401, 403):
            raise PrinterError(f"Moonraker at {self.url} refused access (HTTP {status}): add this machine to "
                               "[authorization] trusted_clients in moonraker.conf")
        try:
            doc = json.loads(text) if text else {}
        except ValueError:
            doc = None
        if not isinstance(doc, dict):
            raise PrinterError(f"{self.url} answered {path.split('?')[0]} with HTTP {status} but not like Moonraker "
                               "(no JSON): check the address and port")
        if status >= 400:
            err = doc.get("error")
            msg = (err.get("message") if isinstance(err, dict) else None) or f"HTTP {status}"
            if path == "/printer/gcode/script":   # Klipper's own refusal (Move out of range, ...), or Klippy gone
                raise PrinterError(f"Klipper did not run the G-code: {msg}")
            raise PrinterError(f"Moonraker refused {path.split('?')[0]}: {msg}")
        return doc.get("result")

    async def query(self, objects: dict[str, list[str]]) -> dict:
        """`printer/objects/query` -> {object: {field: value}}."""
        q = "&".join(f"{name}={','.join(fields)}" for name, fields in objects.items())
        res = await self.request("GET", f"/printer/objects/query?{q}")
        st = res.get("status") if isinstance(res, dict) else None
        if not isinstance(st, dict):
            raise PrinterError(f"Moonraker at {self.url} answered the status query without a status")
        return st

    async def script(self, gcode: str, timeout: float) -> None:
        await self.request("POST", "/printer/gcode/script", {"script": gcode}, timeout=timeout)

    # ---- the Printer port ----------------------------------------------

    async def send(self, gcode: str, timeout: float) -> None:
        st = await self.query({"print_stats": ["state"]})
        job = st.get("print_stats", {}).get("state", "")
        if job in BUSY:
            raise PrinterError(f"a print is {job} on the printer: it has the toolhead, clp moves nothing "
                               "(let it finish or cancel it, then run again)")
        await self.script(f"{gcode}\nM400", timeout)

    async def state(self) -> PrinterState:
        """Klipper's print_stats state as it is ("standby", "printing", "paused", "complete", ...)."""
        st = await self.query({"gcode_move": ["gcode_position"], "print_stats": ["state", "message"]})
        pos = st.get("gcode_move", {}).get("gcode_position") or [0.0, 0.0, 0.0]
        ps = st.get("print_stats", {})
        return PrinterState((float(pos[0]), float(pos[1]), float(pos[2])), state=str(ps.get("state", "standby")),
                            message=str(ps.get("message") or ""))

    async def bed_limits(self) -> BedLimits:
        head = (await self.query({"toolhead": ["axis_minimum", "axis_maximum"]})).get("toolhead", {})
        lo, hi = head.get("axis_minimum"), head.get("axis_maximum")
        if not lo or not hi:
            raise PrinterError("Klipper did not report the axis limits (is it ready? see `klippy.log`)")
        return BedLimits(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), float(hi[2]))

    async def homed_axes(self) -> str:
        """Klipper's toolhead.homed_axes, e.g. "xyz" ("" when not homed). Not part of the port."""
        return str((await self.query({"toolhead": ["homed_axes"]})).get("toolhead", {}).get("homed_axes", ""))

    async def excluded_objects(self) -> set[str]:
        st = await self.query({"exclude_object": ["excluded_objects"]})
        return set(st.get("exclude_object", {}).get("excluded_objects") or [])

    async def keepalive(self) -> None:
        return None   # no hold, no watchdog

    async def notify(self, message: str) -> None:
        try:
            await self.script(f'RESPOND TYPE=echo MSG="clp: {console_text(message)}"', self.query_timeout)
        except PrinterError:
            pass   # a console line is not worth failing for

    async def hand_to_user(self, reason: str) -> None:
        """No print is held here: the user is told on the console and nothing of ours moves on."""
        await self.notify(reason)
