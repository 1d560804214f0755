"""Watching the worker thread a layer runs on (worker.py).

The controller's own steps have time limits, but only while the worker's loop
runs: a crashed worker (its loop stopped) or a hung one (something blocking its
loop) would leave the layer's hold to Klipper's watchdog and every later layer
queued behind it. `run_watched` pings the worker while the layer runs; when it
does not answer within `limit` seconds the layer fails (not judged, the hold is
released by the component at once) and a new worker takes the next layers.
"""
from __future__ import annotations

import asyncio
from typing import Any, Coroutine

from .worker import Worker


class WorkerStuck(RuntimeError):
    pass


async def _noop() -> None:
    return None


def watch_limit(watchdog_timeout: float) -> float:
    """How long the worker may not answer: well inside Klipper's watchdog, never under 3 s."""
    return max(3.0, min(10.0, watchdog_timeout / 3.0))


async def _record(sess, layer: int, z: float, msg: str) -> None:
    """The stuck layer's record in report.json (the controller never wrote it)."""
    from ...control.controller import LayerRecord
    ctl = getattr(sess, "controller", None)
    if ctl is None:
        return
    rec = LayerRecord(index=layer, z=float(z), error=msg)
    ctl.abandoned.add(layer)
    ctl.record.append(rec)
    await asyncio.to_thread(ctl.writer.add_layer, rec.to_dict())


async def run_watched(comp, coro: Coroutine, limit: float, poll: float = 1.0, record: tuple | None = None) -> Any:
    """`coro` on the component's worker; WorkerStuck when the worker stops answering.
    `record` = (session, layer, z): write that layer's not-judged record when it does."""
    worker: Worker = comp.worker
    fut = asyncio.wrap_future(worker.submit(coro))
    while True:
        done, _ = await asyncio.wait({fut}, timeout=poll)
        if done:
            return fut.result()
        why = None
        if not worker._thread.is_alive() or not worker.loop.is_running():
            why = "stopped (crashed)"
        else:
            ping = asyncio.wrap_future(worker.submit(_noop()))
            try:
                await asyncio.wait_for(ping, limit)
            except asyncio.TimeoutError:
                if fut.done():
                    return fut.result()
                why = f"did not answer for {limit:g} s (hung)"
        if why:
            fut.cancel()
            if comp.worker is worker:
                comp.worker = Worker()          # the old one is abandoned (a daemon thread)
            msg = f"the image worker {why}; a new worker takes the next layers"
            if record is not None:
                try:
                    await asyncio.wait_for(comp.worker.run(_record(*record, msg)), 10.0)
                except Exception:  # noqa: BLE001 - the console and moonraker.json still have it
                    pass
            raise WorkerStuck(msg)
