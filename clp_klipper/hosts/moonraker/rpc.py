"""Calls both ways over one stream: the component and its image worker (worker.py).

One JSON object per line. A request is `{"id": N, "m": method, "p": params}`, its
answer `{"id": N, "r": result}` or `{"id": N, "e": message, "k": kind}`; each side
numbers its own requests, and a line with "m" is a request whatever its id. Each
request is served on a task of its own, so a long call (a layer) never holds up a
short one (a ping, a G-code block for that layer). Plain data only: no numpy, so
the component's process never needs it.
"""
from __future__ import annotations

import asyncio
import itertools
import json
import logging
from typing import Any, Awaitable, Callable

log = logging.getLogger("clp_klipper")

LINE_LIMIT = 64 * 1024 * 1024        # a report dict or an image path: far below
Handler = Callable[..., Awaitable[Any]]


class RemoteError(Exception):
    """The other side's handler raised; `kind` is its exception's class name."""

    def __init__(self, message: str, kind: str = "Exception"):
        super().__init__(message)
        self.kind = kind


class ChannelClosed(ConnectionError):
    pass


def _plain(obj: Any) -> Any:
    """What json cannot write: numpy scalars and arrays (child side), sets, the rest as text."""
    tolist = getattr(obj, "tolist", None)
    if tolist is not None:
        return tolist()
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    return str(obj)


def encode(msg: dict) -> bytes:
    return (json.dumps(msg, default=_plain, separators=(",", ":")) + "\n").encode()


class Channel:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                 handlers: dict[str, Handler] | None = None, name: str = "channel"):
        self.reader, self.writer = reader, writer
        self.handlers: dict[str, Handler] = dict(handlers or {})
        self.name = name
        self._ids = itertools.count(1)
        self._waiting: dict[int, asyncio.Future] = {}
        self._tasks: set[asyncio.Task] = set()
        self.closed = False

    async def call(self, method: str, params: dict | None = None, timeout: float | None = None) -> Any:
        if self.closed:
            raise ChannelClosed(f"{self.name}: closed")
        rid = next(self._ids)
        fut = asyncio.get_running_loop().create_future()
        self._waiting[rid] = fut
        try:
            self.writer.write(encode({"id": rid, "m": method, "p": params or {}}))
            await self.writer.drain()
            if timeout is None:
                return await fut
            return await asyncio.wait_for(fut, timeout)
        except ChannelClosed:
            raise
        except (ConnectionError, RuntimeError) as exc:    # the pipe broke under the write
            raise ChannelClosed(f"{self.name}: {exc}") from None
        finally:
            self._waiting.pop(rid, None)

    async def serve(self) -> None:
        """Read until the other side goes away; every waiting call then fails with ChannelClosed."""
        try:
            while True:
                line = await self.reader.readline()
                if not line:
                    break
                try:
                    msg = json.loads(line)
                except ValueError:
                    log.warning("clp_klipper: %s: unreadable line %r", self.name, line[:200])
                    continue
                if "m" in msg:
                    t = asyncio.get_running_loop().create_task(self._answer(msg))
                    self._tasks.add(t)
                    t.add_done_callback(self._tasks.discard)
                    continue
                fut = self._waiting.get(msg.get("id"))
                if fut is None or fut.done():
                    continue
                if "e" in msg:
                    fut.set_exception(RemoteError(str(msg["e"]), str(msg.get("k") or "Exception")))
                else:
                    fut.set_result(msg.get("r"))
        except (ConnectionError, asyncio.IncompleteReadError, ValueError) as exc:   # ValueError: a line over the limit
            log.info("clp_klipper: %s: %s", self.name, exc)
        finally:
            self._close()

    def _close(self) -> None:
        self.closed = True
        for fut in self._waiting.values():
            if not fut.done():
                fut.set_exception(ChannelClosed(f"{self.name}: the other side went away"))
        for t in list(self._tasks):
            t.cancel()
        try:
            self.writer.close()
        except Exception:  # noqa: BLE001 - already gone
            pass

    async def _answer(self, msg: dict) -> None:
        rid, method = msg.get("id"), msg.get("m")
        fn = self.handlers.get(method)
        try:
            if fn is None:
                raise RemoteError(f"no method {method!r}", "LookupError")
            out = {"id": rid, "r": await fn(**(msg.get("p") or {}))}
        except asyncio.CancelledError:
            return
        except Exception as exc:  # noqa: BLE001 - every failure is the caller's answer
            out = {"id": rid, "e": str(exc) or type(exc).__name__,
                   "k": getattr(exc, "kind", None) or type(exc).__name__}
        if self.closed:
            return
        try:
            self.writer.write(encode(out))
            await self.writer.drain()
        except (ConnectionError, RuntimeError):
            pass
