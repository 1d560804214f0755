"""The component's state, typed: the print it follows and the layer hold it serves.

`PrintHandle` is the component's side of one print: its name, report folder, the
per-layer entries it logged, what the image worker said when it opened the
session. The session itself (index, camera, controller) lives in the worker.

`HoldState` is the hold protocol's state machine, one hold at a time:

    idle --begin(ref)--> serving --end_early(why)--> ended early --finish()--> idle
                            |--hand_over(why)-----> handed -------finish()--> idle
                            '--finish()-------------------------------------> idle

`ended` and `handed` remember, per hold id, why a hold is no longer ours (a user's
pause, cancel or emergency stop; escalation's pause given to the user); a hold id
seen again (Klippy restarted and counts from 1) starts clean (`forget`).
"""
from __future__ import annotations

import asyncio
import datetime as _dt
import itertools
import os
import re
import time
from dataclasses import dataclass, field
from typing import Any

from .printer import HoldRef

_sids = itertools.count(1)


def report_dir_for(report_root: str, filename: str) -> str:
    """A new report folder's path: <stamp>_<file name> (another if two prints start in one second)."""
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", os.path.basename(filename))[:80]
    d = os.path.join(report_root, f"{stamp}_{safe}")
    n = 1
    while os.path.exists(d):
        n += 1
        d = os.path.join(report_root, f"{stamp}-{n}_{safe}")
    return d


@dataclass
class PrintHandle:
    """One print as the component follows it (its session runs in the image worker)."""
    filename: str
    path: str
    report_dir: str
    sid: str = field(default_factory=lambda: str(next(_sids)))
    started: float = field(default_factory=time.time)
    job_id: str | None = None
    layers: list[dict] = field(default_factory=list)     # the component's entry per layer
    error: str | None = None                             # why the session has no controller
    has_controller: bool = False
    preflight: dict | None = None
    rejoined: dict | None = None        # continuing a report folder after Moonraker was away (rejoin.py)
    opened: bool = False                # the worker opened it (its error, if any, is in `error`)
    finished: bool = False              # its end is under way (report being written)
    closed: bool = False                # report written, pruned, linked (the component's last step)
    ready: asyncio.Future | None = None # open + preflight done
    recording: set = field(default_factory=set)          # layer tasks that must land before the report closes

    @property
    def inspecting(self) -> bool:
        """Layers are inspected: opened with a controller and a preflight that passed."""
        return self.has_controller and bool((self.preflight or {}).get("ok", True))


@dataclass
class HoldState:
    active: HoldRef | None = None
    print: PrintHandle | None = None            # the active hold's print
    ended: dict[int, str] = field(default_factory=dict)
    handed: dict[int, str] = field(default_factory=dict)

    @property
    def phase(self) -> str:
        if self.active is None:
            return "idle"
        if self.active.hold in self.handed:
            return "handed"
        if self.active.hold in self.ended:
            return "ended early"
        return "serving"

    def begin(self, ref: HoldRef, handle: PrintHandle | None) -> None:
        self.active, self.print = ref, handle

    def finish(self, ref: HoldRef) -> None:
        if self.active is ref:
            self.active = None

    def forget(self, hold: int) -> None:
        self.ended.pop(hold, None)
        self.handed.pop(hold, None)

    def clear(self) -> None:
        """Klippy went away: nothing said about its holds applies any more."""
        self.ended.clear()
        self.handed.clear()

    def end_early(self, why: str) -> HoldRef | None:
        """The active hold, now ended early for `why` (None: no hold, or it already ended)."""
        ref = self.active
        if ref is None or ref.hold in self.ended or ref.hold in self.handed:
            return None
        self.ended[ref.hold] = why
        return ref

    def hand_over(self, hold: int, reason: str) -> None:
        self.handed[hold] = reason

    def gone(self, hold: int) -> str | None:
        """Why `hold` is no longer ours by what was said of it (None: it may still be)."""
        if hold in self.handed:
            return "handed to the user"
        if hold in self.ended:
            return self.ended[hold]
        if self.active is None or self.active.hold != hold:
            return "the hold ended"
        return None

    def status(self) -> dict[str, Any] | None:
        if self.active is None:
            return None
        return {"hold": self.active.hold, "layer": self.active.layer, "phase": self.phase,
                "since_s": round(time.monotonic() - self.active.seen_at, 3)}
