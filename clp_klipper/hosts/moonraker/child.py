"""The image worker: a child process of the component, where each print's session runs.

    python -m clp_klipper.hosts.moonraker.child FD MEMORY_MB

Started, watched and restarted by the component (pool.py). It holds the heavy
part: the indexed G-code, the camera, detection (numpy, OpenCV), the controller,
the report folder and its page, prepare on upload, the annotated image. It speaks
to the component over the socket FD (rpc.py): the component asks for a session, a
layer, a record, a report; the worker's Printer port asks the component for each
thing Klipper must do (a G-code block, a status query) and the component forwards
it to the [clp_hold] extra with the hold's id and token. A worker that dies, hangs
or grows past its memory limit costs the layer it was working on; a new one reads
the print's report folder back and takes the next layer.

Its memory: the component watches the resident size against `worker_memory_mb`;
here the address space is capped too (RLIMIT_AS: what is mapped now plus twice
the limit), so that a runaway allocation fails here before the host runs short.
"""
from __future__ import annotations

import asyncio
import logging
import math
import os
import resource
import signal
import socket
import sys
import time
from typing import Any

from ...errors import ClpError, PrinterError
from .rpc import LINE_LIMIT, Channel, RemoteError

log = logging.getLogger("clp_klipper.worker")

# Test-only fault injection: CLP_WORKER_FAULTS="3=abort,4=kill,5=hang,6=memory,2=detect_crash"
# makes the worker fail that way during that layer's detection (tests/test_stack_faults_worker.py).
FAULTS_ENV = "CLP_WORKER_FAULTS"
RECORD_KEYS = ("judged", "defects_before", "defects_after", "passes", "corrected", "escalated", "skipped", "error",
               "at_wipe")


def _status_kb(key: str, pid: int | str = "self") -> int | None:
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


class RemotePrinter:
    """The Printer port for one layer hold: every call goes to the component."""

    def __init__(self, worker: "ChildWorker", hold: int, layer: int, pf: Any, start: dict | None = None):
        self.worker = worker
        self.hold = hold
        self.layer = layer
        self.pf = pf
        self.answered_at = 0.0             # the last call the component answered for this hold
        # Where the head is, as Klipper last said: the component sends it with the layer (where
        # the hold left it) and each block's answer has it (where the block left it). state()
        # answers from it, no trip; None: unknown (a block failed), asked again.
        self.position: list[float] | None = list(start["position"]) if start and start.get("position") else None
        self.excluded: list[str] | None = list(start.get("excluded_objects") or []) if start else None

    async def _call(self, op: str, **args) -> Any:
        t = time.perf_counter()
        try:
            res = await self.worker.chan.call("port", {"hold": self.hold, "op": op, "args": args})
        except RemoteError as exc:
            raise PrinterError(str(exc)) from None
        finally:
            self.worker.port_calls += 1
            dt = time.perf_counter() - t
            self.worker.port_rtt_s += dt
            key = f"port_{op}"
            self.worker.split[key] = self.worker.split.get(key, 0.0) + dt
        self.worker.port_served_s += float((res or {}).get("dt") or 0.0)
        self.answered_at = time.monotonic()
        return (res or {}).get("r")

    async def send(self, gcode: str, timeout: float) -> None:
        self.position = None
        res = await self._call("send", gcode=gcode, timeout=timeout)
        pos = (res or {}).get("position") if isinstance(res, dict) else None
        if pos:
            self.position = [float(v) for v in pos[:3]]

    async def state(self):
        from ...control.ports import PrinterState
        if self.position is not None:
            # held: a hold that ended since refuses the next block (here, in the component and in Klipper)
            return PrinterState(position=tuple(self.position), state="held", held_by_us=True, hold_id=str(self.hold))
        st = await self._call("state")
        return PrinterState(position=tuple(float(v) for v in st["position"]), state=st["state"],
                            held_by_us=bool(st["held_by_us"]), hold_id=st.get("hold_id"), message=st.get("message") or "")

    async def bed_limits(self):
        from ...control.ports import BedLimits
        # Klipper's axis limits hold for the whole print: asked once per print
        if self.worker.bed is None:
            self.worker.bed = [float(v) for v in await self._call("bed_limits")]
        return BedLimits(*self.worker.bed)

    async def excluded_objects(self) -> set[str]:
        if self.excluded is not None:      # no EXCLUDE_OBJECT runs during the hold (it waits for it)
            return self._file_names(set(self.excluded))
        return self._file_names(set(await self._call("excluded_objects") or []))

    def _file_names(self, klipper_names: set[str]) -> set[str]:
        """Klipper upper-cases object names (EXCLUDE_OBJECT_START NAME=cube_1 -> CUBE_1): give the
        controller the names the file's index uses, so the excluded loops really drop out."""
        from ...gcode.iron import norm_object
        if not klipper_names or self.pf is None:
            return klipper_names
        wanted = {norm_object(n) for n in klipper_names}
        ours = set(self.pf.objects) | {lp.object for lay in self.pf.layers for lp in lay.loops if lp.object}
        return klipper_names | {n for n in ours if norm_object(n) in wanted}

    async def keepalive(self) -> None:
        # A call answered within the last second said the hold was ours and fed its watchdog
        # (the component keeps feeding it while this worker is healthy): no trip for that. The
        # next block is refused all the same if the hold ended meanwhile.
        if time.monotonic() - self.answered_at < 1.0:
            return
        await self._call("keepalive")

    async def notify(self, message: str) -> None:
        await self._call("notify", message=str(message))

    async def hand_to_user(self, reason: str) -> None:
        await self._call("hand_to_user", reason=str(reason))


class ChildWorker:
    def __init__(self, memory_mb: int):
        self.memory_mb = memory_mb
        self.sessions: dict[str, Any] = {}
        self.chan: Channel | None = None
        self.faults = _read_faults(os.environ.get(FAULTS_ENV, ""))
        self.port_calls = 0
        self.port_rtt_s = 0.0
        self.port_served_s = 0.0
        self.current_layer: int | None = None
        self.bed: list[float] | None = None
        self.split: dict[str, float] = {}     # this layer's seconds per step (port trips by op, ...)

    def handlers(self) -> dict:
        out = {"ping": self.ping, "check_options": self.check_options, "open": self.open,
               "preflight": self.preflight, "layer": self.layer, "skipped": self.skipped, "lost": self.lost,
               "report": self.report, "finish": self.finish, "image": self.image, "prepare": self.prepare}
        if self.faults:              # tests only: a fault at once, off any layer

            async def fault(mode: str) -> None:
                await asyncio.to_thread(_fault, mode)

            out["fault"] = fault
        return out

    # ---- the component's requests ------------------------------------------
    async def ping(self) -> dict:
        return {"pid": os.getpid(), "rss_kb": _status_kb("VmRSS"), "sessions": sorted(self.sessions)}

    async def check_options(self, opts: dict) -> None:
        """What the component could not check itself: the detection settings (they need the vision core)."""
        from .options import Options
        Options.from_dict(opts).policy()

    async def open(self, sid: str, opts: dict, filename: str, path: str, report_dir: str, moonraker_url: str,
                   rejoined: dict | None = None, resume: bool = False, enabled: bool = True,
                   answered: list | None = None) -> dict:
        """Open a print's session. `resume`: a worker before this one had it open (it died or
        hung): the report folder's layers so far are read back and continued, as after a
        Moonraker restart (rejoin.py)."""
        from . import rejoin
        from .options import Options
        from .session import PrintSession
        self.bed = None                       # asked again for each print (printer.cfg may have changed)
        sess = PrintSession(Options.from_dict(opts), filename, path, os.path.dirname(report_dir), moonraker_url)
        sess.report_dir = report_dir
        if resume:
            old = rejoin.read_report(report_dir)
            sess.rejoined = {"layers": list((old or {}).get("layers") or []), "started": (old or {}).get("started"),
                             "rejoined": list((old or {}).get("rejoined") or [])}
        elif rejoined is not None:
            sess.rejoined = rejoined
        await sess.open()
        if sess.controller is not None:
            # report.json is written by the session (write_report): right after each layer's
            # answer (off the hold), and for each record of a layer not handled
            sess.controller.writer.flush_s = math.inf
            sess.controller.defer_frames = True
        rejoin.adopt(sess, worker_restart=resume)
        if resume and answered:
            rejoin.restore_answered(sess, answered)
        if resume:
            sess.rejoined = None              # every layer has its record: the component wrote the lost one
        if sess.controller is not None and not enabled:
            sess.controller.set_enabled(False)
        self.sessions[sid] = sess
        return {"error": sess.error, "has_controller": sess.controller is not None, "report_dir": sess.report_dir}

    async def preflight(self, sid: str, settings: dict, bed: list | None, timeout: float) -> dict:
        from ...control.ports import BedLimits
        from .preflight import check_session
        sess = self.sessions[sid]
        return await check_session(sess, settings, BedLimits(*bed) if bed else None, timeout)

    async def layer(self, sid: str, hold: int, layer: int, z: float, rejoined: bool = False,
                    start: dict | None = None) -> dict:
        """One layer: the gap before it (`rejoined`: the component was away meanwhile), then the
        controller's record."""
        from ...control.ports import LayerContext
        from .rejoin import fill_gap
        t0, cpu0 = time.perf_counter(), time.process_time()
        sess = self.sessions[sid]
        if rejoined and not sess.rejoined:
            sess.rejoined = {"layers": [], "started": None}
        self.port_calls, self.port_rtt_s, self.port_served_s = 0, 0.0, 0.0
        self.split = sess.split = {}
        # (the last layer's report write may still run: it never waits for it, and a new
        # worker restores that record from the component's log if this one dies first)
        n = len(sess.layers)
        t = time.perf_counter()
        await fill_gap(sess, layer)
        self.split["gap"] = time.perf_counter() - t
        gap, sess.layers[n:] = sess.layers[n:], []
        self.current_layer = layer
        try:
            rec = await sess.handle(RemotePrinter(self, hold, layer, sess.pf, start),
                                    LayerContext(index=layer, z=z, hold_id=str(hold)))
        finally:
            self.current_layer = None
        out: dict[str, Any] = {"gap": gap, "record": None}
        if rec is not None:
            r = {k: getattr(rec, k, None) for k in RECORD_KEYS}
            r["frames"] = list(getattr(rec, "frames", []) or [])
            r["correct_s"] = round(float((getattr(rec, "durations_s", None) or {}).get("correct", 0.0)), 4)
            out["record"] = r
            if "MemoryError" in str(r.get("error") or ""):
                # the address-space cap stopped an allocation: a clean worker takes the next layer
                out["worker_exit"] = f"went over its memory limit ({self.memory_mb} MB): {r['error']}"
                asyncio.ensure_future(self._exit_after(sess, 3))
        out["child_s"] = time.perf_counter() - t0
        out["port"] = {"calls": self.port_calls, "rtt_s": self.port_rtt_s, "served_s": self.port_served_s}
        # where the layer's time went, ms: port_<op> (each Printer call's trip, its serving by the
        # component and Klipper included), the controller's steps (durations_s: move, settle,
        # capture, detect, correct; plan, frames, report), sim (camera: sim's scene), snapshot
        split = dict(self.split, port_served=self.port_served_s, child_cpu=time.process_time() - cpu0)
        if rec is not None:
            split.update((k, float(v)) for k, v in (getattr(rec, "durations_s", None) or {}).items() if v)
        ctl = sess.controller
        split.update(getattr(ctl, "split", None) or {})
        out["split_ms"] = {k: round(1000 * v, 2) for k, v in split.items()}
        # the previous layer's work after its answer (off the hold): frames, report, snapshot
        out["split_ms"].update({f"after_{k}": round(v, 2) for k, v in sess.after_ms.items()})
        # started now, run once this answer is written (the handler returns first): the
        # report, the webcam image
        sess.after_layer(rec)
        return out

    async def _exit_after(self, sess, status: int) -> None:
        """Exit once the answer is out and the layer's record is on disk."""
        await asyncio.sleep(0.2)
        await self.settle_all(5.0)
        os._exit(status)

    async def settle_all(self, timeout: float) -> None:
        """Every session's last report write done (or `timeout` passed)."""
        pending = [s.after for s in self.sessions.values() if s.after is not None and not s.after.done()]
        if pending:
            await asyncio.wait(pending, timeout=timeout)

    async def skipped(self, sid: str, layer: int, z: float, why: str) -> None:
        await self.sessions[sid].record_skipped(layer, z, why)

    async def lost(self, sid: str, layer: int, z: float, msg: str) -> None:
        """The record of a layer a worker before this one died or hung on."""
        from ...control.controller import LayerRecord
        ctl = self.sessions[sid].controller
        if ctl is None:
            return
        if any(int(e.get("index", -1)) == layer for e in ctl.writer.data["layers"]):
            return
        rec = LayerRecord(index=layer, z=float(z), error=msg)
        ctl.abandoned.add(layer)
        ctl.record.append(rec)
        ctl.writer.add_layer(rec.to_dict())
        await self.sessions[sid].write_report()

    async def report(self, sid: str) -> dict | None:
        sess = self.sessions.get(sid)
        if sess is None or sess.controller is None:
            return None
        return sess.controller.report()

    async def finish(self, sid: str) -> dict | None:
        """Write the report (and its page) in a thread of its own: never in the way of the next
        print's layers on this worker's loop."""
        sess = self.sessions.pop(sid, None)
        if sess is None:
            return None
        await sess.settled()
        async with sess.writing():          # the last layer's write first, then the end's
            return await asyncio.to_thread(asyncio.run, sess.finish())

    async def image(self, report_dir: str, layer: int, kind: str) -> str:
        """The layer's annotated frame written next to its raw one; the component serves the file."""
        from .images import layer_image
        data = await asyncio.to_thread(layer_image, report_dir, layer, kind)
        path = os.path.join(report_dir, f"layer_{layer:04d}_{kind}_view.jpg")
        tmp = path + ".part"
        with open(tmp, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
        return path

    async def prepare(self, path: str, bed: list | None, calibration: str | None = None, lift: float = 1.0) -> dict:
        from ...control.ports import BedLimits
        from .upload import prepare_path
        return await asyncio.to_thread(prepare_path, path, BedLimits(*bed) if bed else None, calibration, lift)

    # ---- faults (tests only) ----------------------------------------------------
    def install_faults(self) -> None:
        if not self.faults:
            return
        import clp_klipper.control.steps as steps
        orig = steps.run_detect
        worker = self
        loop = asyncio.get_running_loop()

        def run_detect(*a, **kw):
            mode = worker.faults.pop(worker.current_layer, None)
            if mode:
                log.warning("clp worker: injected fault %s at layer %s", mode, worker.current_layer)
                sys.stderr.flush()
                if mode == "hang":
                    # a native call that never returns, on the loop as in detection's thread:
                    # nothing answers the component's pings any more
                    loop.call_soon_threadsafe(time.sleep, 3600)
                _fault(mode)
            return orig(*a, **kw)

        steps.run_detect = run_detect


def _read_faults(spec: str) -> dict[int, str]:
    out = {}
    for part in filter(None, (p.strip() for p in spec.split(","))):
        k, _, v = part.partition("=")
        out[int(k)] = v.strip()
    return out


def _fault(mode: str) -> None:
    if mode == "detect_crash":
        raise RuntimeError("injected detection crash")
    if mode == "abort":
        os.abort()
    if mode == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    if mode == "hang":
        time.sleep(3600)
    if mode == "memory":
        import numpy as np
        hog = []
        while True:                 # about 1 GB/s until someone stops it
            hog.append(np.ones(16 * 1024 * 1024 // 8))
            time.sleep(0.015)
    raise ClpError(f"unknown fault {mode!r}")


def _cap_address_space(memory_mb: int) -> None:
    mapped_kb = _status_kb("VmSize") or 0
    cap = (mapped_kb * 1024) + 2 * memory_mb * 1024 * 1024
    try:
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    except (ValueError, OSError) as exc:
        log.warning("clp worker: address space not capped: %s", exc)


async def serve(fd: int, memory_mb: int) -> None:
    sock = socket.socket(fileno=fd)
    reader, writer = await asyncio.open_unix_connection(sock=sock, limit=LINE_LIMIT)
    worker = ChildWorker(memory_mb)
    worker.chan = Channel(reader, writer, worker.handlers(), name="clp worker")
    worker.install_faults()
    await worker.chan.serve()
    # The component went away (Moonraker stopped or killed): stop at once, as the vision did
    # inside Moonraker; only a report write under way (the last layer's, a few ms) ends first.
    # Nothing more is written: the next component continues the report folder (rejoin.py),
    # and a late write of ours would overwrite what it adopted.
    await worker.settle_all(2.0)
    os._exit(0)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    fd, memory_mb = int(args[0]), int(args[1])
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(message)s")
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # Ctrl-C on Moonraker's terminal: the component stops us
    # the heavy imports now, so that the first layer does not pay for them
    import cv2  # noqa: F401
    import numpy  # noqa: F401

    from ...control import controller  # noqa: F401
    from ...gcode import index  # noqa: F401
    _cap_address_space(memory_mb)
    asyncio.run(serve(fd, memory_mb))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
