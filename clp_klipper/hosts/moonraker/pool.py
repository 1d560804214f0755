"""The component's image worker: one child process (child.py), started, watched, restarted.

Every call to the worker is watched while it runs:

* the worker died (a native crash, `os.abort()`, SIGKILL, the kernel's OOM killer):
  its socket closes and its exit status says how;
* it hangs: its loop does not answer a ping within `ping_limit` seconds (well inside
  the hold's watchdog), or a call takes longer than its deadline of the worker's own
  time (time spent on the component's side, running the layer's G-code blocks in
  Klipper, does not count);
* it grows past `worker_memory_mb` of resident memory (read from /proc every poll).

Any of these kills the worker and fails the call with WorkerLost (the reason in
words); the next call starts a new worker, which opens the print's session again
from its report folder (`resume`). While a layer runs and the worker is healthy,
the hold's watchdog is kept fed from here, so a fault is always ended by the
component, never left to the watchdog.

Nothing here imports numpy or OpenCV: this runs in Moonraker's process.
"""
from __future__ import annotations

import asyncio
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Awaitable, Callable

from .rpc import LINE_LIMIT, Channel, ChannelClosed

log = logging.getLogger("clp_klipper")

PortHandler = Callable[[int, str, dict], Awaitable[Any]]
PKG_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
START_TIMEOUT = 60.0            # importing numpy and OpenCV on a Pi 3: a few seconds


class WorkerLost(RuntimeError):
    """The worker died, hung or went over its memory limit during a call."""


@dataclass
class PortClock:
    """Time a call spent waiting for the component (Klipper running its blocks): not the worker's own."""
    port_s: float = 0.0
    inflight: int = 0
    busy_since: float = 0.0

    def own_s(self, started: float, now: float) -> float:
        busy = (now - self.busy_since) if self.inflight else 0.0
        return now - started - self.port_s - busy


@dataclass
class WorkerProcess:
    number: int
    proc: subprocess.Popen
    chan: Channel
    started: float = field(default_factory=time.monotonic)
    sessions: set[str] = field(default_factory=set)      # sessions open in this worker
    reason: str | None = None                            # why we ended it
    serve_task: asyncio.Task | None = None
    opening: asyncio.Lock = field(default_factory=asyncio.Lock)   # one open of a session at a time

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def alive(self) -> bool:
        return self.reason is None and self.proc.poll() is None and not self.chan.closed

    def rss_mb(self) -> float | None:
        try:
            with open(f"/proc/{self.proc.pid}/status", encoding="ascii") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        return int(line.split()[1]) / 1024.0
        except (OSError, ValueError, IndexError):
            return None
        return None

    def kill(self, reason: str) -> None:
        if self.reason is None:
            self.reason = reason
        if self.proc.poll() is None:
            try:
                self.proc.kill()
            except OSError:
                pass

    async def exit_reason(self) -> str:
        """Why the worker is gone, in words."""
        if self.reason is not None:
            return self.reason
        rc = self.proc.poll()
        if rc is None:
            try:
                rc = await asyncio.wait_for(asyncio.to_thread(self.proc.wait), 2.0)
            except asyncio.TimeoutError:
                self.kill("stopped answering (its socket closed)")
                return self.reason or "stopped answering"
        if rc < 0:
            try:
                name = signal.Signals(-rc).name
            except ValueError:
                name = f"signal {-rc}"
            what = {"SIGABRT": "aborted", "SIGKILL": "was killed", "SIGSEGV": "crashed"}.get(name, "died")
            self.reason = f"{what} ({name})"
        else:
            self.reason = f"exited (status {rc})"
        return self.reason


class WorkerPool:
    """One worker at a time ("a small pool": a print needs no more)."""

    def __init__(self, opts, port_handler: PortHandler, python: str | None = None, ping_limit: float = 10.0):
        self.opts = opts
        self.port_handler = port_handler
        self.python = python or sys.executable
        self.ping_limit = ping_limit
        self.current: WorkerProcess | None = None
        self.starts = 0
        self.losses: list[dict] = []                      # the last faults: when, which worker, why
        self.clock: PortClock | None = None
        self.peak_rss_mb = 0.0
        self._lock = asyncio.Lock()
        self._opens: dict[str, Callable[[], dict]] = {}  # sid -> the open() arguments of a session

    # ---- starting --------------------------------------------------------------
    async def worker(self) -> WorkerProcess:
        async with self._lock:
            w = self.current
            if w is not None and w.alive:
                return w
            if w is not None:
                w.kill(w.reason or "replaced")
            self.current = await self._start()
            return self.current

    async def _start(self) -> WorkerProcess:
        parent, child = socket.socketpair()
        env = dict(os.environ)
        env["PYTHONPATH"] = PKG_ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        try:
            proc = subprocess.Popen([self.python, "-m", "clp_klipper.hosts.moonraker.child", str(child.fileno()),
                                     str(int(self.opts.worker_memory_mb))],
                                    pass_fds=(child.fileno(),), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                    stderr=subprocess.PIPE, env=env, close_fds=True, start_new_session=True)
        finally:
            child.close()
        self.starts += 1
        number = self.starts
        threading.Thread(target=_forward_log, args=(proc, number), name=f"clp-worker-{number}-log", daemon=True).start()
        reader, writer = await asyncio.open_unix_connection(sock=parent, limit=LINE_LIMIT)
        chan = Channel(reader, writer, {"port": self._port}, name=f"clp worker {number}")
        w = WorkerProcess(number, proc, chan)
        w.serve_task = asyncio.get_running_loop().create_task(chan.serve())
        try:
            await self._watched(w, "ping", {}, START_TIMEOUT)
            await self._watched(w, "check_options", {"opts": self.opts.to_dict()}, 30.0)
        except WorkerLost as exc:
            raise WorkerLost(f"did not start: {exc}") from None
        except Exception as exc:  # noqa: BLE001 - RemoteError: an option only the worker can check
            w.kill("refused the options")
            raise WorkerLost(f"refused the [clp_klipper] options: {exc}") from None
        log.info("clp_klipper: image worker %d started (pid %d)", number, proc.pid)
        return w

    async def stop(self) -> None:
        w, self.current = self.current, None
        if w is not None:
            w.kill("stopped")
            await asyncio.to_thread(w.proc.wait)

    # ---- sessions --------------------------------------------------------------
    def register(self, sid: str, open_args: Callable[[], dict]) -> None:
        """How to open session `sid` in a worker (called again, with resume, in a new one)."""
        self._opens[sid] = open_args

    def forget(self, sid: str) -> None:
        self._opens.pop(sid, None)

    async def open(self, sid: str, deadline: float = 300.0) -> dict:
        w = await self.worker()
        async with w.opening:
            res = await self._watched(w, "open", {"sid": sid, **self._opens[sid](), "resume": False}, deadline)
            w.sessions.add(sid)
        return res

    async def _with_session(self, sid: str, keepalive=None) -> WorkerProcess:
        w = await self.worker()
        if sid in w.sessions or sid not in self._opens:
            return w
        async with w.opening:          # a layer and a record may both ask a new worker at once
            if sid not in w.sessions:
                await self._watched(w, "open", {"sid": sid, **self._opens[sid](), "resume": True}, 300.0, keepalive)
                w.sessions.add(sid)
                log.info("clp_klipper: image worker %d took up print session %s from its report folder", w.number, sid)
        return w

    async def call(self, method: str, deadline: float = 60.0, sid: str | None = None, keepalive=None,
                   keepalive_every: float = 5.0, **params) -> Any:
        """`method` on the worker (with session `sid` open in it), watched; `keepalive()` is
        awaited every `keepalive_every` seconds while the worker is healthy."""
        w = await (self._with_session(sid, keepalive) if sid is not None else self.worker())
        if sid is not None:
            params["sid"] = sid
        return await self._watched(w, method, params, deadline, keepalive, keepalive_every)

    # ---- watching ----------------------------------------------------------------
    async def _watched(self, w: WorkerProcess, method: str, params: dict, deadline: float,
                       keepalive: Callable[[], Awaitable[Any]] | None = None, keepalive_every: float = 5.0) -> Any:
        clock = PortClock()
        if method == "layer":
            self.clock = clock
        started = time.monotonic()
        task = asyncio.ensure_future(w.chan.call(method, params))
        ping: asyncio.Future | None = None
        last_ping = last_keep = started
        try:
            while True:
                done, _ = await asyncio.wait({task}, timeout=0.1)
                if done:
                    try:
                        return task.result()
                    except ChannelClosed:
                        raise WorkerLost(await w.exit_reason()) from None
                now = time.monotonic()
                if not w.alive:
                    continue                      # its socket closes next: the call fails with the reason
                rss = w.rss_mb()
                if rss is not None:
                    self.peak_rss_mb = max(self.peak_rss_mb, rss)
                    if rss > self.opts.worker_memory_mb:
                        w.kill(f"went over its memory limit ({rss:.0f} MB resident, worker_memory_mb: "
                               f"{self.opts.worker_memory_mb})")
                        continue
                own = clock.own_s(started, now)
                if own > deadline:
                    w.kill(f"took over {deadline:g} s for {method} (hung)")
                    continue
                if ping is not None and ping.done():
                    if isinstance(ping.exception(), asyncio.TimeoutError) and w.alive:
                        w.kill(f"did not answer for {self.ping_limit:.1f} s (hung)")
                        continue
                    ping = None
                if ping is None and now - last_ping >= 1.0 and method != "ping":
                    last_ping = now
                    ping = asyncio.ensure_future(w.chan.call("ping", {}, timeout=self.ping_limit))
                    ping.add_done_callback(_retrieve)
                if keepalive is not None and now - last_keep >= keepalive_every:
                    last_keep = now
                    asyncio.ensure_future(_quiet(keepalive()))
        finally:
            if self.clock is clock:
                self.clock = None
            if ping is not None and not ping.done():
                ping.cancel()
            if not task.done():
                task.cancel()
            if w.reason is not None and w is self.current:
                self.losses = (self.losses + [{"at": time.time(), "worker": w.number, "method": method,
                                               "why": w.reason}])[-20:]

    async def _port(self, hold: int, op: str, args: dict | None = None) -> dict:
        """A Printer call of the worker's controller: served by the component."""
        clock = self.clock
        t = time.perf_counter()
        if clock is not None:
            if not clock.inflight:
                clock.busy_since = time.monotonic()
            clock.inflight += 1
        try:
            r = await self.port_handler(int(hold), str(op), dict(args or {}))
        finally:
            dt = time.perf_counter() - t
            if clock is not None:
                clock.inflight -= 1
                if not clock.inflight:
                    clock.port_s += time.monotonic() - clock.busy_since
        return {"r": r, "dt": dt}


def _retrieve(fut: asyncio.Future) -> None:
    """A ping's failure is read in the watch loop, or not at all (the call ended first)."""
    if not fut.cancelled():
        fut.exception()


async def _quiet(aw) -> None:
    try:
        await aw
    except Exception:  # noqa: BLE001 - a keepalive that fails: the next block says why
        pass


def _forward_log(proc: subprocess.Popen, number: int) -> None:
    """The worker's log lines into Moonraker's log (its stderr, read in a thread)."""
    wlog = logging.getLogger("clp_klipper.worker")
    assert proc.stderr is not None
    for raw in proc.stderr:
        line = raw.decode(errors="replace").rstrip()
        if line:
            wlog.info("clp worker %d: %s", number, line)
    proc.stderr.close()
