"""The controller's Printer port over a MarlinLink (control.ports.Printer).

`send` runs the lines followed by M400 and returns on M400's ok, i.e. once the
moves have finished. The print waits between layers because the streamer sends
the next layer only after the controller returns, so there is no hold to arm:
`keepalive` is a no-op (the streamer keeps the printer's menu with G4 P0).
Positions come from M114; object exclusion from the M486 commands the stream
has sent.

Ownership: once the printer's owner has paused it (or it stopped for
supervision) or cancelled, `send` refuses at once and sends nothing (no capture
move, no ironing, no return move); the commands of a send in progress that were
not written yet are dropped (`owner_took_over`). `cut` then says the turn was cut
short: the streamer puts the file's position and modes back after the resume.
While the firmware waits for its user (M600), a send waits with it.
"""
from __future__ import annotations

import asyncio
import logging
import time
from typing import Callable

from ...control.ports import BedLimits, PrinterState
from ...errors import PrinterError
from .host import Modal
from .protocol import MarlinLink, clean

log = logging.getLogger(__name__)


class QueuedBehindUserWait(PrinterError):
    """The printer waits for its user (M600): the commands are queued and run after the wait."""


class MarlinPrinter:
    def __init__(self, link: MarlinLink, *, bed: BedLimits | None = None, modal: Modal | None = None,
                 on_notify: Callable[[str], None] | None = None,
                 on_hand_to_user: Callable[[str], None] | None = None):
        self.link = link
        self.bed = bed or BedLimits()
        self.modal = modal if modal is not None else Modal()
        self.state_name = "held"        # between layers the print waits on us
        self.on_notify = on_notify or (lambda m: log.info("%s", m))
        self.on_hand_to_user = on_hand_to_user
        self.handed_to_user: str | None = None
        self.cut = False              # a send was refused or cut short because the owner took over
        self._job = None

    def sent_of_last(self) -> int:
        """How many lines of the last send were written (a send cut short by the owner)."""
        return self._job.sent if self._job is not None else 0

    def _owner(self) -> str | None:
        return self.link.cancelled or self.link.held

    def owner_took_over(self, kind: str = "", text: str = "") -> None:
        """The printer paused / stopped for supervision: what we have not written yet stays unsent."""
        job = self._job
        if job is not None and not job.done.is_set():
            self.cut = True
            self.link.drop_job(job, f"the printer's owner has the print ({self._owner() or kind}); clp sends nothing")

    async def send(self, gcode: str, timeout: float) -> None:
        why = self._owner()
        if why:
            self.cut = True
            self._job = None                # nothing of this send was written
            raise PrinterError(f"the printer's owner has the print ({why}); clp sends nothing")
        lines = [c for c in (clean(s) for s in gcode.splitlines()) if c]
        for c in lines:
            self.modal.feed(c)
        job = self._job = self.link.submit(lines + ["M400"], name="controller commands")
        try:
            await self._wait(job, timeout)
        except PrinterError:
            if self._owner():
                self.cut = True
            raise
        except Exception as exc:   # never let a transport error escape as something else
            raise PrinterError(f"sending to the printer failed: {exc}") from None

    async def _wait(self, job, timeout: float) -> None:
        """Until the printer has run `job`. A user wait on the printer (M600) ends the wait with
        PrinterError at once, the job staying queued (it runs, in order, after the wait)."""
        end = time.monotonic() + timeout
        while not await asyncio.to_thread(job.done.wait, 0.2):
            if self.link.user_wait_since is not None:
                raise QueuedBehindUserWait("the printer waits for its user (filament change); these commands run after it")
            if time.monotonic() > end and not self.link.held:
                raise PrinterError(f"printer did not finish {job.name} within {timeout:.0f} s")
        if job.error:
            raise job.error

    async def state(self) -> PrinterState:
        if self.link.fatal:
            return PrinterState(self._pos(), state="error", message=str(self.link.fatal))
        self.link.position = None
        why = self._owner()
        if why:
            return PrinterState(self._pos(), state="cancelled" if self.link.cancelled else "paused", message=why)
        job = self.link.submit(["M114"], name="position query")
        await asyncio.to_thread(self.link.wait_job, job, max(self.link.ok_timeout * 3, 5.0))
        return PrinterState(self._pos(), state=self.state_name, held_by_us=self.state_name == "held")

    def _pos(self) -> tuple[float, float, float]:
        """Where the nozzle is. M114 rounds to 0.01 mm: when it agrees with the position the
        stream commanded, the commanded one (full precision) is returned, so a return move lands
        exactly where the file left the nozzle; when they disagree, the firmware is right."""
        p, m = self.link.position, self.modal
        if m.x is not None and m.y is not None and m.z is not None:
            if p is None or max(abs(p[0] - m.x), abs(p[1] - m.y), abs(p[2] - m.z)) <= 0.011:
                return (m.x, m.y, m.z)
        if p is not None:
            return (p[0], p[1], p[2])
        return (m.x or 0.0, m.y or 0.0, m.z or 0.0)

    async def bed_limits(self) -> BedLimits:
        return self.bed

    async def excluded_objects(self) -> set[str]:
        m = self.modal
        return {m.objects.get(i, f"object{i}") for i in m.cancelled}

    async def keepalive(self) -> None:
        return None

    async def notify(self, message: str) -> None:
        self.on_notify(message)
        if self._owner():
            return
        text = "".join(ch for ch in message if 32 <= ord(ch) < 127 and ch not in ";*")[:60]
        try:
            job = self.link.submit([f"M117 {text}"], name="notify")
            await asyncio.to_thread(job.wait, max(self.link.ok_timeout * 3, 5.0))
        except PrinterError:
            pass   # a message on the LCD is not worth failing a layer for

    async def hand_to_user(self, reason: str) -> None:
        """Escalation: the streamer parks the print and the user decides (resume / stop)."""
        self.handed_to_user = reason
        if self.on_hand_to_user:
            self.on_hand_to_user(reason)
