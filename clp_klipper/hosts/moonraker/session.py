"""One print's session: the indexed file, the camera, the controller, the report
folder. Built and driven in the image worker (child.py), never in Moonraker's process.

With `camera: sim` the camera renders the layer being printed with the
simulator's defect model (seeded), from where Klipper says the head is, and an
ironing pass sent to Klipper seals the simulated defects it passes over:
the closed loop runs on the real stack with no camera and no printer.
"""
from __future__ import annotations

import asyncio
import datetime as _dt
import os
import re
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from ...control.ports import LayerContext
from ...errors import ClpError
from .options import Options

if TYPE_CHECKING:  # pragma: no cover
    from .child import RemotePrinter as HoldPrinter


_AFTER_POOL = None
_EXTRUDES = re.compile(r"(?im)^[ \t]*G[0-3](?![0-9])[^;\n]*\bE")   # a move line with an E word


def _after_pool():
    """One thread for the work after a layer's answer (frames, report, webcam image): in that
    order, one job at a time, and never queued in front of a hold's capture or detection
    (those use the loop's default executor). Not at a lower priority: a thread the OS
    holds back while it has the GIL would hold the loop back with it."""
    global _AFTER_POOL
    if _AFTER_POOL is None:
        from concurrent.futures import ThreadPoolExecutor
        _AFTER_POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="clp-after")
    return _AFTER_POOL


async def _later(fn, *args):
    return await asyncio.get_running_loop().run_in_executor(_after_pool(), fn, *args)


class HoldProxy:
    """The Printer port the controller holds for the whole print; it forwards to the
    current layer's printer (child.RemotePrinter: each hold has its own id and watchdog)."""

    def __init__(self, session: "PrintSession"):
        self.session = session
        self.current: "HoldPrinter | None" = None

    def _p(self) -> "HoldPrinter":
        if self.current is None:
            from ...errors import PrinterError
            raise PrinterError("no layer hold is active")
        return self.current

    async def send(self, gcode: str, timeout: float) -> None:
        p = self._p()
        await p.send(gcode, timeout)
        scene = self.session.scene
        if scene is not None:
            t = time.perf_counter()
            pos = getattr(p, "position", None)
            if pos is not None and not _EXTRUDES.search(gcode):
                scene.pos = tuple(pos)      # nothing extruded, nothing sealed: Klipper said where the head is
            else:
                scene.sent(gcode)
            self.session.spent("sim", t)

    async def state(self):
        st = await self._p().state()
        if self.session.scene is not None:
            self.session.scene.pos = st.position
        return st

    async def bed_limits(self):
        return await self._p().bed_limits()

    async def excluded_objects(self):
        return await self._p().excluded_objects()

    async def keepalive(self) -> None:
        await self._p().keepalive()

    async def notify(self, message: str) -> None:
        await self._p().notify(message)

    async def hand_to_user(self, reason: str) -> None:
        await self._p().hand_to_user(reason)


class RealTimeLatency:
    """`camera: sim` on a real printer host takes as long as a real camera would (sim_latency, in
    wall-clock seconds): a hold then lasts long enough to be seen, paused or cancelled."""

    def __init__(self, camera, latency_s: float):
        self.camera = camera
        self.latency_s = float(latency_s)

    async def capture(self, after: float, timeout: float):
        await asyncio.sleep(min(self.latency_s, max(0.0, timeout - 0.05)))
        return await self.camera.capture(after, timeout)


class SimScene:
    """What `camera: sim` needs of a printer: the layer, the defect model, the head position."""

    def __init__(self, pf, preset_name: str, seed: int):
        from ..sim import DefectModel, preset
        self.pf = pf
        self.model = DefectModel(pf, preset(preset_name), seed)
        self.layer = None
        self.pos = (0.0, 0.0, 0.0)
        self.clock_s = 0.0
        self.passes = 0

    # SimCamera reads printer.layer, printer.model, printer.m.pos and printer.clock_s
    @property
    def m(self):
        return self

    def start_layer(self, layer) -> None:
        self.layer = layer
        self.model.inject(layer)

    def sent(self, gcode: str) -> None:
        """An ironing pass sealing the simulated defects it passes over (moves at the layer's Z)."""
        if self.layer is None:
            return
        from ..sim import SimMachine
        mach = SimMachine()
        mach.set_state(self.layer.end_state)
        mach.pos = [float(v) for v in self.pos[:3]]
        motion = mach.run(gcode)
        seg = [s for s, z in zip(motion.segments, motion.zs) if abs(z - self.layer.z) < 0.05]
        if seg:
            self.model.iron(self.layer.index, np.asarray(seg, float), self.passes)
            self.passes += 1
        self.pos = (float(mach.pos[0]), float(mach.pos[1]), float(mach.pos[2]))


class PrintSession:
    def __init__(self, opts: Options, filename: str, path: str, report_root: str, moonraker_url: str):
        self.opts = opts
        self.filename = filename
        self.path = path
        self.started = time.time()
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        safe = re.sub(r"[^A-Za-z0-9._-]+", "_", os.path.basename(filename))[:80]
        self.report_dir = os.path.join(report_root, f"{stamp}_{safe}")
        n = 1
        while os.path.exists(self.report_dir):   # two prints in one second
            n += 1
            self.report_dir = os.path.join(report_root, f"{stamp}-{n}_{safe}")
        self.moonraker_url = moonraker_url
        self.pf = None
        self.wipe_starts: dict[int, tuple[float, float]] = {}   # layer -> its WIPE_Z START corner
        self.controller = None
        self.camera = None
        self.chamber = None
        self.scene: SimScene | None = None
        self.proxy = HoldProxy(self)
        self.error: str | None = None
        self.job_id: str | None = None
        self.layers: list[dict] = []          # gap entries (rejoin.fill_gap), handed to the component
        self.rejoined: dict | None = None     # continuing a report folder (rejoin.py)
        self.finished = False
        self.opened = False                  # open() has run (its error, if any, is in `error`)
        self.closed = False                  # report written, pruned, linked (the component's last step)
        self._shows: set = set()             # webcam images being rendered
        self._writing: asyncio.Lock | None = None   # one report.json write at a time, in order
        self.after: asyncio.Future | None = None    # the last layer's work after its answer
        self.after_ms: dict[str, float] = {}        # and how long its parts took (ms)
        self.split: dict[str, float] = {}    # the layer's seconds per step (the worker's layer call sets it)

    def spent(self, key: str, since: float) -> None:
        self.split[key] = self.split.get(key, 0.0) + time.perf_counter() - since

    # ---- on the worker loop -------------------------------------------
    async def open(self) -> None:
        """Index the file and build camera + controller (errors are kept, the print goes on)."""
        try:
            await asyncio.to_thread(self._open_sync)
        except ClpError as exc:
            self.error = str(exc)
        except Exception as exc:  # noqa: BLE001 - anything here must not stop the print
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.opened = True

    def _open_sync(self) -> None:
        from ...control.controller import Controller
        from ...gcode.index import index_file
        from ...vision.camera import CameraModel

        self.pf = index_file(self.path)
        if not self.pf.prepared:
            # Copied in by SFTP/Samba or printed from another folder: no CAPTURE_LAYER will come.
            raise ClpError(f"{os.path.basename(self.path)} has no CAPTURE_LAYER hooks, so its layers are not inspected "
                           "(upload it through Moonraker with prepare_on_upload, or run `clp prepare` on it)")
        from ...gcode.wipe import file_wipe_starts
        # layers whose wipe starts at their capture pose: captured there, the head stays for WIPE_Z
        self.wipe_starts = file_wipe_starts(self.pf.data)   # the index's own bytes: no second read
        src = self.opts.camera.strip().lower()
        settings_extra: dict[str, Any] = {"host": "moonraker", "camera": self.opts.camera}
        if src == "sim":
            from ..sim import SimCamera, sim_camera_model
            cal = sim_camera_model(self.pf)
            self.scene = SimScene(self.pf, self.opts.sim_preset, self.opts.sim_seed)
            self.camera = SimCamera(self.scene, cal, seed=self.opts.sim_seed)
            if self.opts.sim_latency:
                self.camera = RealTimeLatency(self.camera, self.opts.sim_latency)
            settings_extra.update({"preset": self.opts.sim_preset, "seed": self.opts.sim_seed, "simulated": True})
        else:
            from ...cameras import open_camera
            path = os.path.expanduser(self.opts.calibration)
            if not os.path.exists(path):
                raise ClpError(f"camera calibration {path} not found: run `clp calibrate` and set [clp_klipper] calibration")
            cal = CameraModel.from_yaml(path)
            self.camera = open_camera(self.opts.camera, self.opts.camera_settings, moonraker_url=self.moonraker_url)
            if self.camera is None:
                raise ClpError("camera: none - layers are not inspected")
        if self.opts.light_on_gcode or self.opts.light_off_gcode:
            # the same light every layer: on, settle, capture, off (sent within the hold, like every block)
            from ...cameras.light import LitCamera
            self.camera = LitCamera(self.camera, self.proxy, self.opts.light_on_gcode, self.opts.light_off_gcode,
                                    self.opts.light_settle)
            settings_extra["light"] = {"on": self.opts.light_on_gcode, "off": self.opts.light_off_gcode,
                                       "settle_s": self.opts.light_settle}
        os.makedirs(self.report_dir, exist_ok=True)
        chamber = None
        if self.opts.chamber_camera:
            from ...cameras import open_camera
            chamber = open_camera(self.opts.chamber_camera, moonraker_url=self.moonraker_url)
            settings_extra["chamber_camera"] = self.opts.chamber_camera
        self.chamber = chamber
        self.controller = Controller(self.pf, self.proxy, self.camera, cal, self.opts.policy(),
                                     report_dir=self.report_dir, source_name=os.path.basename(self.filename),
                                     settings_extra=settings_extra, chamber_camera=chamber)

    async def handle(self, printer: "HoldPrinter", ctx: LayerContext):
        """The controller's LayerRecord for this layer, or None when there is no controller."""
        if self.controller is None:
            return None
        self.proxy.current = printer
        try:
            if self.scene is not None and self.pf is not None:
                t = time.perf_counter()
                lay = self.controller.layer_for(ctx) if hasattr(self.controller, "layer_for") else None
                if lay is not None:
                    self.scene.start_layer(lay)
                    self.scene.passes = 0
                self.spent("sim", t)
            start = self.wipe_starts.get(ctx.index)
            if start is not None:
                ctx.extra.setdefault("wipe_start", start)
            return await self.controller.handle_layer(ctx)
        finally:
            # only our own: an abandoned layer (its worker hung or died) may finish late,
            # while the next layer runs on a new worker
            if self.proxy.current is printer:
                self.proxy.current = None

    def after_layer(self, rec) -> None:
        """What does not decide the layer, started once its answer is on its way (the hold is
        released meanwhile): its frames, report.json (atomic, fsync), then the webcam image.
        What it needs is taken now: the next layer may start before it is done."""
        ctl = self.controller
        frames = ctl.take_frames() if ctl is not None and hasattr(ctl, "take_frames") else []
        view = getattr(ctl, "last_view", None)
        self.after = asyncio.ensure_future(self._after_layer(rec, frames, view))

    async def _after_layer(self, rec, frames: list, view: dict | None) -> None:
        import logging
        ctl = self.controller
        self.after_ms = {}
        try:
            t = time.perf_counter()
            if frames:
                # the frames before the report that names them
                failed = set(await _later(ctl.write_frames, frames))
                if failed:
                    _drop_frames(ctl.writer.data["layers"], failed)
                self.after_ms["frames"] = 1000 * (time.perf_counter() - t)
            t = time.perf_counter()
            await self.write_report()
            self.after_ms["report"] = 1000 * (time.perf_counter() - t)
        except OSError as exc:
            logging.getLogger("clp_klipper").warning("clp_klipper: report.json not written: %s", exc)
        try:
            self.show_layer(rec, view)
        except Exception as exc:  # noqa: BLE001 - the webcam image never costs the layer
            logging.getLogger("clp_klipper").warning("clp_klipper: webcam image not rendered: %s", exc)

    async def settled(self) -> None:
        """The last layer's report write done (what comes next is recorded after it)."""
        if self.after is not None and not self.after.done():
            await asyncio.shield(self.after)

    async def write_report(self) -> None:
        """report.json as the controller has it now, replaced whole (atomic, fsync), off the
        loop, one write at a time: each write takes the data when its turn comes, so a
        later write never loses to an earlier one."""
        ctl = self.controller
        if ctl is None or ctl.writer.dir is None:
            return
        from ...control.report import write_json_atomic
        async with self.writing():
            data = ctl.writer.data
            data = dict(data, layers=list(data["layers"]))     # layer dicts are not changed once added
            await _later(write_json_atomic, ctl.writer.path, data)

    def writing(self) -> asyncio.Lock:
        """Held while report.json is written (by write_report, or the report's end)."""
        if self._writing is None:
            self._writing = asyncio.Lock()
        return self._writing

    def show_layer(self, rec, view: dict | None = None) -> None:
        """The layer's annotated image for the `clp` webcam: rendered once, after its last
        inspection, in a thread of its own (the hold is released meanwhile), written atomically."""
        view = view if view is not None else getattr(self.controller, "last_view", None)
        path = self.opts.webcam_file
        if not path or rec is None or view is None or view.get("layer") != rec.index or not view.get("frames"):
            return      # not inspected: the previous layer's image stays
        from ...report.snapshot import verdict_of
        job = (view, self.controller.calibration, verdict_of(rec), path)
        fut = asyncio.get_running_loop().run_in_executor(_after_pool(), self._snapshot, job)
        self._shows.add(fut)
        fut.add_done_callback(self._shown)

    def _snapshot(self, job) -> None:
        t = time.perf_counter()
        write_snapshot(*job)
        self.after_ms["snapshot"] = 1000 * (time.perf_counter() - t)

    def _shown(self, fut) -> None:
        self._shows.discard(fut)
        if not fut.cancelled() and fut.exception() is not None:
            import logging
            logging.getLogger("clp_klipper").warning("clp_klipper: webcam image not written: %s", fut.exception())

    async def record_skipped(self, layer: int, z: float, why: str) -> None:
        """A layer printed without a hold (inspection disabled, a pause pending): in report.json
        as not inspected, with why."""
        ctl = self.controller
        if ctl is None:
            return
        from ...control.controller import LayerRecord
        rec = LayerRecord(index=layer, z=float(z), skipped=why)
        await self.settled()
        ctl.record.append(rec)
        ctl.writer.add_layer(rec.to_dict())
        await self.write_report()

    async def finish(self) -> dict | None:
        if self.finished:
            return None
        self.finished = True
        if self.controller is None:
            return None
        try:
            return await self.controller.finish()
        finally:
            close = getattr(self.camera, "close", None)
            if close is not None and self.scene is None:
                try:
                    await close()
                except Exception:  # noqa: BLE001
                    pass
            close = getattr(getattr(self, "chamber", None), "close", None)
            if close is not None:
                try:
                    await close()
                except Exception:  # noqa: BLE001
                    pass


def _drop_frames(layers: list[dict], names: set[str]) -> None:
    """Frames that could not be written, out of the records that named them."""
    for lay in reversed(layers[-4:]):
        if any(f in names for f in lay.get("frames") or []):
            lay["frames"] = [f for f in lay["frames"] if f not in names]
            lay["captures"] = [c for c in lay.get("captures") or [] if c.get("frame") not in names]


def write_snapshot(view: dict, camera, verdict: str, path: str) -> None:
    """Render the layer's webcam image (report/snapshot.py) and replace the file whole."""
    from pathlib import Path

    from ...report.common import write_atomic
    from ...report.snapshot import layer_snapshot
    pose, frame = view["frames"][0]
    jpg = layer_snapshot(frame, camera, pose, view["z"], view["loops"], view["defects"], layer=view["layer"],
                         pass_no=view["pass"], verdict=verdict)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_atomic(Path(path), jpg)
