"""A thread with its own asyncio loop, where the controller runs.

Moonraker's loop must stay responsive while a layer is inspected (image
capture, detection, report writing): the controller runs here, whatever it
does inside; the Printer port hops back to Moonraker's loop for every call to
Klippy (`on_host`).
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import threading
from typing import Any, Awaitable, Coroutine


class Worker:
    def __init__(self, name: str = "clp-worker"):
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_forever()

    def submit(self, coro: Coroutine) -> concurrent.futures.Future:
        return asyncio.run_coroutine_threadsafe(coro, self.loop)

    async def run(self, coro: Coroutine) -> Any:
        """Run `coro` on the worker loop; await it from another loop."""
        return await asyncio.wrap_future(self.submit(coro))

    def call(self, fn, *args) -> concurrent.futures.Future:
        """Run a plain function on the worker loop's default executor."""
        return self.submit(asyncio.to_thread(fn, *args))

    def stop(self) -> None:
        if self.loop.is_running():
            self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=5)


async def on_host(host_loop: asyncio.AbstractEventLoop, aw: Awaitable, timeout: float | None = None) -> Any:
    """Await `aw` on `host_loop` (Moonraker's) from the worker loop."""

    async def _go():
        if timeout is None:
            return await aw
        return await asyncio.wait_for(aw, timeout)

    return await asyncio.wrap_future(asyncio.run_coroutine_threadsafe(_go(), host_loop))
