"""The `[clp_klipper]` Moonraker component: the closed loop inside Moonraker.

Loaded by Moonraker from its `[clp_klipper]` section (the module
install/moonraker/clp_klipper.py, linked into Moonraker's components folder,
re-exports `load_component`). It

* answers the `[clp_hold]` Klipper extra (klippy/extras/clp_hold.py): after each
  layer CAPTURE_LAYER's CLP_HOLD calls the remote method `clp_hold_begin` with
  the hold's id and token; the component accepts (or declines: no controller
  for this print, a failed preflight), runs the controller for that layer on
  its image worker, a child process (pool.py, child.py: detection, the camera,
  the report and the G-code index never run in Moonraker's process), forwards
  the controller's G-code blocks to the extra's `clp_hold/run` endpoint (the
  held command runs them: nothing else drives the head meanwhile) and ends the
  hold with `clp_hold/release` and the layer's one console line; a worker that
  dies, hangs or grows past its memory limit costs that one layer (not judged,
  released at once) and a new worker takes the next;
* ends a hold early when a user asks for a pause, a cancel, a restart or an
  emergency stop (their command waits for the hold, which keeps Klipper's
  G-code queue): queued blocks are dropped and their command runs next;
* keeps the enabled flag in Moonraker's database and pushes it to the macros
  whenever Klippy becomes ready; CLP_ENABLE / CLP_DISABLE typed on the console
  are written back to the database;
* serves GET /server/clp/status, POST /server/clp/enable, GET /server/clp/report,
  GET /server/clp/image; sends `notify_clp_layer` per layer and a RESPOND line;
* lists the last inspected layer as Moonraker webcam `clp` (webcam.py) and serves the
  report page behind Moonraker's authorisation (reportweb.py);
* prepares G-code files uploaded through Moonraker (before Moonraker reads
  their metadata, off its loop, atomically; a file with hooks is left alone);
* keeps each print's report folder (pruned to `report_retention`), linked to
  Moonraker's job history entry.

A Moonraker remote method's exception is only logged by Moonraker: every
failure here is also written to the printer console.
"""
from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import shutil
import time
from typing import Any

from .history import JobFields
from .mqtt import MqttResults
from .options import Options, read_options
from .pool import WorkerLost, WorkerPool
from .printer import HoldRef, console_text, hold_state, klippy_requester, serve_port
from .reportweb import report_url
from .state import HoldState, PrintHandle, report_dir_for

log = logging.getLogger("clp_klipper")

STATE_OBJ = "gcode_macro _CLP_STATE"
ANSWERED_KEYS = ("layer", "z", "judged", "defects_before", "defects_after", "passes", "corrected", "escalated",
                 "skipped", "error", "at_wipe", "frames")
HOLD_OBJ = "clp_hold"
REMOTE_METHOD = "clp_hold_begin"
SUBSCRIBE = {
    HOLD_OBJ: ["enabled", "holding", "holds", "held", "skipped", "no_controller", "declined", "watchdog",
               "ended_early", "last_outcome"],
    "print_stats": ["state", "filename"],
}
MAX_LAYER_LOG = 2000
DEFAULT_HOLD_TIMEOUT = 30.0
# Console commands that must not wait for the rest of an inspection: the hold ends
# at once (queued blocks dropped) and they run next.
_URGENT = re.compile(r"^\s*(M112|PAUSE|CANCEL_PRINT|FIRMWARE_RESTART|RESTART|SDCARD_RESET_FILE|M600)\b", re.I | re.M)


def load_component(config) -> "ClpKlipper":
    try:
        return ClpKlipper(config)
    except config.error as exc:
        # Moonraker only logs a failed component: show it where the UI shows warnings too.
        config.get_server().add_warning(f"clp_klipper not loaded: {exc}")
        raise


class ClpKlipper:
    def __init__(self, config) -> None:
        self.server = config.get_server()
        self.eventloop = self.server.get_event_loop()
        app_args = self.server.get_app_args()
        self.data_path = app_args.get("data_path") or os.path.expanduser("~/printer_data")
        self.opts: Options = read_options(config, self.data_path)
        self.klippy_apis = self.server.lookup_component("klippy_apis")
        self.file_manager = self.server.lookup_component("file_manager")
        database = self.server.lookup_component("database")
        self.db = database.register_local_namespace("clp_klipper")
        self.enabled = True
        self.klippy_ready = False
        self.klippy_objects: set[str] = set()
        self.hold_state_missing = False     # an older [clp_hold] without clp_hold/state: status queries then
        self.klippy_request = klippy_requester(self.server)
        self.hold_timeout = DEFAULT_HOLD_TIMEOUT   # [clp_hold] watchdog_timeout, read from Klipper
        self.bed: list[float] | None = None  # Klipper's axis limits [xmin, ymin, xmax, ymax, zmax] (prepare on upload)
        self.kstate: dict[str, dict] = {}
        self.pool = WorkerPool(self.opts, self._serve_port)      # the image worker (a child process)
        self.session: PrintHandle | None = None
        self.last_session: PrintHandle | None = None
        self.hs = HoldState()               # the hold being served, and what was said of earlier ones
        self.layer_listeners: list = []     # fn(entry) for each layer's entry, as it is logged
        self.layer_log: list[dict] = []
        self.errors: list[str] = []
        self.prepared: list[dict] = []
        self.reports: dict[str, str] = {}
        self._pushing = False
        self._tasks: set[asyncio.Task] = set()
        self.job_fields = JobFields(self.server)     # clp's figures in Moonraker's job history
        self.mqtt = MqttResults(self.server, self.opts.mqtt_topic, self.opts.mqtt_discovery)
        self.layer_listeners.append(self._mqtt_layer)
        port = app_args.get("port") or self.server.get_host_info().get("port") or 7125
        self.moonraker_url = f"http://127.0.0.1:{port}"
        os.makedirs(self.opts.report_path, exist_ok=True)

        srv = self.server
        srv.register_endpoint("/server/clp/status", ["GET"], self._ep_status)
        srv.register_endpoint("/server/clp/enable", ["POST"], self._ep_enable)
        srv.register_endpoint("/server/clp/report", ["GET"], self._ep_report)
        self._register_image_endpoint()
        self.webcam, self.reportweb = self._web_parts()
        srv.register_notification("clp_klipper:clp_layer")
        srv.register_event_handler("server:klippy_ready", self._on_klippy_ready)
        srv.register_event_handler("server:klippy_disconnect", self._on_klippy_gone)
        srv.register_event_handler("server:klippy_shutdown", self._on_klippy_gone)
        srv.register_remote_method(REMOTE_METHOD, self._on_hold_begin)
        srv.register_event_handler("klippy_apis:pause_requested", self._on_pause_requested)
        srv.register_event_handler("klippy_apis:cancel_requested", self._on_cancel_requested)
        srv.register_event_handler("klippy_connection:gcode_received", self._on_gcode_received)
        srv.register_event_handler("history:history_changed", self._on_history_changed)
        if self.opts.prepare_on_upload:
            self._hook_uploads()
        if config.get("watchdog_timeout", None) is not None:
            self.server.add_warning("[clp_klipper] watchdog_timeout has moved to [clp_hold] in printer.cfg "
                                    "(the hold's watchdog is Klipper's now): remove it from moonraker.conf")

    def _web_parts(self):
        """The clp webcam (the last inspected layer) and the report page, served by Moonraker."""
        from .reportweb import ReportWeb
        from .webcam import ClpWebcam
        return ClpWebcam(self), ReportWeb(self)

    @property
    def loop(self) -> asyncio.AbstractEventLoop:
        return self.eventloop.asyncio_loop

    @property
    def active(self) -> HoldRef | None:
        """The hold being served (None between holds)."""
        return self.hs.active

    # ---- start / stop ----------------------------------------------------
    async def component_init(self) -> None:
        self.enabled = bool(await self.db.get("enabled", True))
        self.reports = dict(await self.db.get("reports", {}) or {})
        if self.opts.mqtt_publish:
            self.mqtt.attach()     # Moonraker's own [mqtt], when configured
        await self.webcam.component_init()

    async def close(self) -> None:
        ref = self.hs.active
        if self.klippy_ready:
            try:
                if ref is not None:      # never leave a hold to its watchdog
                    await asyncio.wait_for(self.klippy_request("clp_hold/release", ref.args(
                        outcome="ended", message=f"layer {ref.layer}: Moonraker is stopping: the print goes on")), 3.0)
            except Exception:  # noqa: BLE001 - Moonraker is going away
                pass
        if self.session is not None and self.session.has_controller:
            try:
                await asyncio.wait_for(self.pool.call("finish", deadline=10.0, sid=self.session.sid), 10.0)
            except Exception:  # noqa: BLE001
                pass
        await self.pool.stop()

    def spawn(self, coro) -> asyncio.Task:
        t = self.eventloop.create_task(coro)
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)
        return t

    async def console(self, msg: str, error: bool = False) -> None:
        if HOLD_OBJ in self.klippy_objects:
            # Through the extra: at once even during a hold (G-code would wait for it), and no
            # command of ours in the console history.
            text = msg[5:] if msg.startswith("clp: ") else msg
            if await self._request_quiet("clp_hold/say", {"message": text, "error": error}) is None:
                return
        kind = "TYPE=error " if error else 'PREFIX="clp:" '
        try:
            await self.klippy_apis.run_gcode(f'RESPOND {kind}MSG="{console_text(msg)}"')
        except Exception:  # noqa: BLE001 - Klippy gone: the log has it
            pass

    async def fail(self, msg: str) -> None:
        log.error("clp_klipper: %s", msg)
        self.errors = (self.errors + [f"{time.strftime('%H:%M:%S')} {msg}"])[-50:]
        await self.console(("clp: " + msg) if not msg.startswith("clp") else msg, error=True)

    # ---- Klippy ------------------------------------------------------------
    async def _on_klippy_ready(self) -> None:
        try:
            self.klippy_objects = set(await self.klippy_apis.get_object_list(default=[]))
            self.hold_state_missing = False
            if HOLD_OBJ not in self.klippy_objects:
                await self.fail("the [clp_hold] Klipper extra is not loaded (install.sh links klippy/extras/clp_hold.py "
                                 "into Klipper; restart Klipper): layers are not inspected")
            if STATE_OBJ not in self.klippy_objects:
                await self.fail("macros/clp.cfg is not included in printer.cfg ([include clp.cfg]): layers are not inspected")
                return
            await self._push_settings()
            await self._read_klipper()
            status = await self.klippy_apis.subscribe_objects(
                {k: v for k, v in SUBSCRIBE.items() if k in self.klippy_objects}, self._on_status)
            self.kstate = {k: dict(v) for k, v in (status or {}).items()}
            self.klippy_ready = True
            self.webcam.klippy_ready()
            self._check_state()
        except Exception as exc:  # noqa: BLE001
            await self.fail(f"could not connect to the macros: {exc}")

    async def _push_settings(self) -> bool:
        """The enabled flag (kept in Moonraker's database) into the extra."""
        if HOLD_OBJ not in self.klippy_objects:
            return False
        self._pushing = True
        try:
            # controller: a controller answers again (a clp agent that stopped said it would not)
            await self.klippy_request("clp_hold/set", {"enabled": self.enabled, "controller": True})
            return True
        finally:
            self._pushing = False

    async def _read_klipper(self) -> None:
        """The bed (for prepare on upload) and the hold's watchdog, as Klipper has them."""
        objs: dict[str, Any] = {"toolhead": ["axis_minimum", "axis_maximum"]}
        if HOLD_OBJ in self.klippy_objects:
            objs[HOLD_OBJ] = ["watchdog_timeout"]
        try:
            q = await self.klippy_apis.query_objects(objs)
        except Exception:  # noqa: BLE001 - prepare falls back to the file's own bed shape
            self.bed = None
            return
        try:
            lo, hi = q["toolhead"]["axis_minimum"], q["toolhead"]["axis_maximum"]
            self.bed = [float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), float(hi[2])]
        except (KeyError, TypeError, ValueError, IndexError):
            self.bed = None
        self.hold_timeout = float((q.get(HOLD_OBJ) or {}).get("watchdog_timeout") or DEFAULT_HOLD_TIMEOUT)
        self.pool.ping_limit = ping_limit(self.hold_timeout)

    def _on_klippy_gone(self) -> None:
        self.klippy_ready = False
        self.kstate = {}
        self.hs.clear()

    def _on_status(self, status: dict, eventtime: float) -> None:
        for obj, vals in status.items():
            self.kstate.setdefault(obj, {}).update(vals)
        self._check_state()

    def _check_state(self) -> None:
        st = self.kstate.get(HOLD_OBJ, {})
        # Console CLP_ENABLE / CLP_DISABLE: the database follows (it is the truth across restarts).
        if st and not self._pushing and "enabled" in st and bool(st["enabled"]) != self.enabled:
            self.enabled = bool(st["enabled"])
            self.db.insert("enabled", self.enabled)
        self._check_print()

    def _check_print(self) -> None:
        ps = self.kstate.get("print_stats", {})
        state, filename = ps.get("state"), ps.get("filename")
        if state in ("printing", "paused") and filename:
            if self.session is None or self.session.filename != filename or self.session.finished:
                self._start_session(filename)
        elif state in ("complete", "cancelled", "error", "standby") and self.session is not None:
            sess, self.session = self.session, None
            self.last_session = sess       # status and report keep showing it while it is written
            self.spawn(self._finish_session(sess, state))

    # ---- one print -----------------------------------------------------------
    def _start_session(self, filename: str) -> None:
        if self.session is not None and not self.session.finished:
            self.spawn(self._finish_session(self.session, "replaced"))
        path = os.path.join(self.file_manager.get_directory("gcodes"), filename)
        sess = PrintHandle(filename, path, report_dir_for(self.opts.report_path, filename))
        self.session = sess
        self.mqtt.status("printing", filename)
        self.pool.register(sess.sid, lambda: self._open_args(sess))
        sess.ready = asyncio.ensure_future(self._open_session(sess), loop=self.loop)   # _finish_session waits for it

    def _open_args(self, sess: PrintHandle) -> dict:
        """What the image worker needs to open `sess` (again, in a new worker: `resume`)."""
        return {"opts": self.opts.to_dict(), "filename": sess.filename, "path": sess.path,
                "report_dir": sess.report_dir, "moonraker_url": self.moonraker_url,
                "rejoined": sess.rejoined, "enabled": bool((sess.preflight or {}).get("ok", True)),
                # the last layers the worker answered: a new worker restores any whose report
                # write the old one did not finish (it writes after the answer)
                "answered": [{k: e.get(k) for k in ANSWERED_KEYS} for e in sess.layers if "judged" in e][-3:]}

    async def _open_session(self, sess: PrintHandle) -> None:
        """Open the print's session in the image worker, then its preflight (preflight.py):
        before the first hold. Holds wait for this, so it says nothing on the console itself
        (a console line sent as G-code would wait for the hold): the findings are said on a
        task of their own."""
        from . import rejoin
        await rejoin.prepare(self, sess)          # a print already under way: continue its report
        try:
            res = await self.pool.open(sess.sid)
            sess.error, sess.has_controller = res.get("error"), bool(res.get("has_controller"))
        except Exception as exc:  # noqa: BLE001 - WorkerLost, or the worker refused: the print goes on
            sess.error = f"the image worker could not open the print: {exc}"
        finally:
            sess.opened = True
        try:
            q = await self.klippy_apis.query_objects({"configfile": ["settings"]})
            settings = (q.get("configfile") or {}).get("settings") or {}
            timeout = min(self.opts.policy(check_detect=False).capture_timeout_s, self.hold_timeout / 4)
            if sess.error and not sess.has_controller and "image worker" in sess.error:
                raise RuntimeError(sess.error)
            sess.preflight = await self.pool.call("preflight", deadline=timeout + 60.0, sid=sess.sid,
                                                  settings=settings, bed=self.bed, timeout=timeout)
        except Exception as exc:  # noqa: BLE001 - a preflight that cannot run says so and never stops the print
            sess.preflight = {"ok": False, "checks": [], "failed": ["preflight"], "message": f"preflight could not run: {exc}"}
        self.spawn(self._announce_session(sess))

    async def _announce_session(self, sess: PrintHandle) -> None:
        if sess.error:
            await self.fail(f"{os.path.basename(sess.filename)}: {sess.error}; the print goes on without inspection")
        pf = sess.preflight
        for w in pf.get("warnings") or []:
            await self.fail(f"{os.path.basename(sess.filename)}: {w}")
        if pf["ok"]:
            await self.console(pf["message"])
            return
        for c in pf["checks"]:
            if not c["ok"] and not (sess.error and c["message"] == sess.error):
                await self.fail(f"preflight: {c['message']}")
        if sess.has_controller or not sess.error:
            await self.fail(pf["message"])

    async def _finish_session(self, sess: PrintHandle, state: str) -> None:
        sess.finished = True
        # Let a layer still being handled (print cancelled during its hold) land in the report first.
        for _ in range(300):
            if self.hs.active is None or self.hs.print is not sess:
                break
            await asyncio.sleep(0.1)
        # A print that ends while its session still opens (a fast print, a cancel in the first
        # layer), or right after a layer not inspected: its controller and those records first,
        # else its report stays unfinished (and the next print of the file would continue it).
        waits = [f for f in (getattr(sess, "ready", None), *getattr(sess, "recording", ())) if f is not None and not f.done()]
        if waits:
            await asyncio.wait(waits, timeout=60.0)
        summary = None
        try:
            # In the worker, in a thread of its own with a time limit: writing the report (and its
            # page) must never hold up the next print's layers.
            if sess.has_controller:
                summary = await self.pool.call("finish", deadline=120.0, sid=sess.sid)
        except WorkerLost as exc:
            await self.fail(f"the report of {sess.filename} was not finished: the image worker {exc} "
                             "(report.json is kept; the page may be missing)")
        except Exception as exc:  # noqa: BLE001
            await self.fail(f"could not write the report of {sess.filename}: {exc}")
        finally:
            self.pool.forget(sess.sid)
        self.last_session = sess
        try:
            await self._close_session(sess, state, summary)
        finally:
            sess.closed = True

    async def _close_session(self, sess: PrintHandle, state: str, summary) -> None:
        if not sess.has_controller:
            return
        meta = {"filename": sess.filename, "job_id": sess.job_id, "state": state, "started": sess.started,
                "finished": time.time(), "summary": (summary or {}).get("summary") if isinstance(summary, dict) else None,
                "layers": sess.layers}
        try:
            with open(os.path.join(sess.report_dir, "moonraker.json"), "w", encoding="utf-8") as fh:
                json.dump(meta, fh, indent=1, default=str)
        except OSError as exc:
            await self.fail(f"could not write {sess.report_dir}/moonraker.json: {exc}")
        if sess.job_id:
            self.reports[sess.job_id] = os.path.basename(sess.report_dir)
        self._prune_reports()
        self.mqtt.print_done(meta)
        self.db.insert("reports", self.reports)
        self.db.insert("last_report", os.path.basename(sess.report_dir))
        self.spawn(self.reportweb.announce(sess))

    def _prune_reports(self) -> None:
        root = self.opts.report_path
        try:
            dirs = sorted(d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d)))
        except OSError:
            return
        keep = set(dirs[-self.opts.report_retention:])
        for d in dirs:
            if d not in keep and not (self.session and os.path.basename(self.session.report_dir) == d):
                shutil.rmtree(os.path.join(root, d), ignore_errors=True)
        self.reports = {j: d for j, d in self.reports.items() if d in keep}

    def _on_history_changed(self, evt: dict) -> None:
        job = (evt or {}).get("job") or {}
        if evt.get("action") == "added" and self.session is not None and job.get("filename") == self.session.filename:
            self.session.job_id = job.get("job_id")

    # ---- someone else wants the printer ------------------------------------------
    def _on_pause_requested(self) -> None:
        self._end_early("a pause was requested")

    def _on_cancel_requested(self) -> None:
        self._end_early("a cancel was requested")

    def _on_gcode_received(self, script: str) -> None:
        # A console or UI script waits for the hold (it keeps Klipper's G-code queue); these
        # must not wait for the rest of an inspection. M112 typed as a script is one of them:
        # Moonraker's emergency_stop endpoint acts at once without us.
        m = _URGENT.search(str(script or ""))
        if m:
            self._end_early(f"{m.group(1).upper()} was sent")

    def _end_early(self, why: str) -> None:
        ref = self.hs.end_early(why)
        if ref is None:
            return
        msg = f"layer {ref.layer}: inspection ended, {why}"
        self.spawn(self._request_quiet("clp_hold/release", ref.args(outcome="ended", message=msg)))

    async def _request_quiet(self, endpoint: str, params: dict) -> str | None:
        try:
            await self.klippy_request(endpoint, params)
            return None
        except Exception as exc:  # noqa: BLE001
            return str(exc)

    # ---- one layer hold --------------------------------------------------------
    def hold_gone(self, hold: int) -> str | None:
        """Why `hold` can no longer be driven (None while it is ours)."""
        said = self.hs.gone(hold)
        if said and said != "the hold ended":
            return said
        if not self.klippy_ready:
            return "Klippy disconnected"
        if said:
            return said
        ps = self.kstate.get("print_stats", {}).get("state")
        if ps in ("cancelled", "error", "complete"):
            return f"the print is {ps}"
        return None

    def handed_over(self, hold: int, reason: str) -> None:
        self.hs.hand_over(hold, reason)

    async def _serve_port(self, hold: int, op: str, args: dict) -> Any:
        """A Printer call of the worker's controller (printer.py)."""
        return await serve_port(self, hold, op, args)

    def _on_hold_begin(self, hold: int = 0, token: str = "", layer: int = 0, z: float = 0.0,
                       file: str = "", skip: str = "", **_extra) -> None:
        """The extra's remote method: a layer is done; Klipper waits for our answer."""
        ref = HoldRef(int(hold), str(token), int(layer), float(z), str(file or ""))
        # a restarted Klippy counts holds from 1 again: nothing said about an old one applies
        self.hs.forget(ref.hold)
        self._ensure_session(ref.file)
        if skip:
            t = self.spawn(self._record_skipped(ref, skip, self.session))
        else:
            t = self.spawn(self._serve_hold(ref))
        if self.session is not None:
            self.session.recording.add(t)

    def _ensure_session(self, path: str) -> None:
        """The hold can come before print_stats says `printing` (a short first layer)."""
        if not path:
            return
        root = self.file_manager.get_directory("gcodes")
        rel = os.path.relpath(path, root) if os.path.isabs(path) else path
        if rel.startswith(".."):
            return
        if self.session is None or self.session.filename != rel or self.session.finished:
            self._start_session(rel)

    async def _record_skipped(self, ref: HoldRef, why: str, sess: PrintHandle | None = None) -> None:
        # the layer's own print (the task can start after that print's end cleared self.session)
        entry = {"layer": ref.layer, "hold": ref.hold, "z": round(ref.z, 4), "skipped": why,
                 "outcome": "not inspected", "hold_s": 0.0}
        # logged in the order the layers came; report.json's record follows
        if sess is not None:
            sess.layers.append(entry)
        self._publish(entry)
        if sess is not None:
            try:
                if sess.ready is not None:
                    await asyncio.wait_for(asyncio.shield(sess.ready), 30.0)
                if sess.has_controller:
                    await self.pool.call("skipped", sid=sess.sid, layer=ref.layer, z=ref.z, why=why)
            except Exception as exc:  # noqa: BLE001 - the report misses a line; the print goes on
                log.warning("clp_klipper: layer %d not recorded: %s", ref.layer, exc)

    def _decline_reason(self, sess: PrintHandle | None) -> str | None:
        """Why this layer will not be inspected, known before any move (None: hold it)."""
        if sess is None:
            return "no print session"
        if sess.error:
            return sess.error
        pf = sess.preflight
        if pf is not None and not pf.get("ok", True):
            return pf.get("message") or "preflight failed"
        if sess.opened and not sess.has_controller:
            return "no controller for this print"
        return None

    async def _serve_hold(self, ref: HoldRef) -> None:
        t0 = ref.seen_at
        sess = self.session
        entry: dict[str, Any] = {"layer": ref.layer, "hold": ref.hold, "z": round(ref.z, 4)}
        why = self._decline_reason(sess)
        if why is None and self.hs.active is not None:
            why = f"hold {self.hs.active.hold} is still being served"
        if why is not None:
            await self._request_quiet("clp_hold/accept", ref.args(inspect=False, reason=why))
            entry.update(skipped=why, outcome="not inspected")
            self._log_layer(sess, entry, t0)
            await self._report_not_inspected(sess, ref, why)
            return
        self.hs.begin(ref, sess)
        res = None
        lost = None
        split: dict[str, float] = {"begin": time.monotonic() - t0}
        try:
            t = time.monotonic()
            await self.klippy_request("clp_hold/accept", ref.args(inspect=True))
            split["accept"] = time.monotonic() - t
            t = time.monotonic()
            res = await self._inspect_layer(sess, ref, split)
            split["layer_call"] = time.monotonic() - t
        except _NotInspected as exc:
            entry["skipped"] = str(exc)
        except WorkerLost as exc:
            lost = f"image worker {exc}: a new worker takes the next layer"
            entry["error"] = lost
            log.error("clp_klipper: layer %d: %s", ref.layer, lost)
        except Exception as exc:  # noqa: BLE001 - the hold must be ended whatever happened
            entry["error"] = f"{type(exc).__name__}: {exc}"
            if not self.hold_gone(ref.hold):
                log.error("clp_klipper: layer %d: %s", ref.layer, entry["error"])
        rec = (res or {}).get("record")
        if sess is not None and res is not None:
            sess.layers.extend(res.get("gap") or [])          # layers that went by while we were away
        if rec is None and sess is not None and not sess.has_controller and "error" not in entry:
            entry["skipped"] = sess.error or "no controller for this print"
        if rec is not None:
            entry.update(rec)
            if res.get("worker_exit"):
                lost = f"image worker {res['worker_exit']}: a new worker takes the next layer"
                entry["error"] = lost
            entry["worker_overhead_ms"] = res.get("overhead_ms")
            entry["worker_calls"] = 1 + int((res.get("port") or {}).get("calls") or 0)
        # history reads its fields when the job finishes: in before the (last) layer is released
        if rec is None and entry.get("skipped") and "error" not in entry:
            # in report.json before the release: the next layer's record comes after it
            await self._report_not_inspected(sess, ref, entry["skipped"])
        entry["hold_s"] = round(time.monotonic() - t0, 4)
        if sess is not None:
            self.job_fields.update(sess.layers + [entry])
        t = time.monotonic()
        split["before_release"] = t - t0
        entry["outcome"] = await self._end_hold(ref, entry)
        split["release"] = time.monotonic() - t
        if res is not None:
            split["child"] = float(res.get("child_s") or 0.0)
            entry["hold_split_ms"] = {**{k: round(1000 * v, 2) for k, v in split.items()}, **(res.get("split_ms") or {})}
        self.hs.finish(ref)
        self._log_layer(sess, entry, t0)
        if lost is not None and sess is not None and sess.has_controller:
            await self._record_lost(sess, ref, lost)

    async def _record_lost(self, sess: PrintHandle, ref: HoldRef, msg: str) -> None:
        """The layer a worker was lost on, in report.json: written by the next worker, which opens
        the print again from its report folder (so it is ready for the next layer)."""
        try:
            await self.pool.call("lost", deadline=300.0, sid=sess.sid, layer=ref.layer, z=ref.z, msg=msg)
        except Exception as exc:  # noqa: BLE001 - the console and moonraker.json still have it
            log.warning("clp_klipper: layer %d: its record was not written: %s", ref.layer, exc)

    async def _report_not_inspected(self, sess: PrintHandle | None, ref: HoldRef, why: str) -> None:
        """A layer the controller never saw (declined: a failed preflight, ...) in report.json too."""
        if sess is None or not sess.has_controller:
            return
        try:
            await self.pool.call("skipped", sid=sess.sid, layer=ref.layer, z=ref.z, why=why)
        except Exception as exc:  # noqa: BLE001 - the report misses a line; the print goes on
            log.warning("clp_klipper: layer %d not recorded: %s", ref.layer, exc)

    async def _inspect_layer(self, sess: PrintHandle | None, ref: HoldRef, split: dict) -> dict | None:
        """The worker's answer for this layer: {"record": ..., "gap": [...], "overhead_ms": ...}."""
        if sess is None:
            return None
        if sess.ready is not None:
            # the first layer can end before the session has indexed the file: keep the hold alive meanwhile
            deadline = time.monotonic() + max(10.0, self.hold_timeout * 3)
            while not sess.ready.done():
                if time.monotonic() > deadline:
                    raise TimeoutError("the print's file was not indexed in time")
                await asyncio.wait({sess.ready}, timeout=min(2.0, self.hold_timeout / 3))
                await self.klippy_request("clp_hold/keepalive", ref.args())
        why = self._decline_reason(sess)
        if why is not None:
            raise _NotInspected(why)

        async def keepalive():
            # the worker is alive and inside its deadline: the hold's watchdog must not end the layer
            if not self.hold_gone(ref.hold):
                await self.klippy_request("clp_hold/keepalive", ref.args())

        gap = sess.rejoined                   # set: layers may have gone by unrecorded before this one
        # where the hold left the head and what is excluded, sent with the layer: the worker's
        # controller asks for neither (two trips fewer, and no wait for Klippy's status tick)
        t = time.perf_counter()
        start = await hold_state(self, ref)
        split["start_state"] = time.perf_counter() - t
        t = time.perf_counter()
        res = await self.pool.call("layer", deadline=self.opts.worker_layer_timeout, sid=sess.sid, keepalive=keepalive,
                                   keepalive_every=max(1.0, min(5.0, self.hold_timeout / 4)),
                                   hold=ref.hold, layer=ref.layer, z=ref.z, rejoined=gap is not None, start=start)
        wall = time.perf_counter() - t
        if sess.rejoined is gap:              # (not a new gap begun while this layer ran: a disconnect)
            sess.rejoined = None
        port = res.get("port") or {}
        # the process boundary's cost: the layer call's own trip, and each Printer call's trip
        # beyond the time the component took to serve it
        res["overhead_ms"] = round(1000 * (max(0.0, wall - float(res.get("child_s") or wall)) +
                                           max(0.0, float(port.get("rtt_s", 0.0)) - float(port.get("served_s", 0.0)))), 2)
        return res

    async def _end_hold(self, ref: HoldRef, entry: dict) -> str:
        """Release the hold with the layer's console line (or hand it to the user's PAUSE)."""
        hs = self.hs
        if ref.hold in hs.ended:
            return f"ended early: {hs.ended[ref.hold]}"
        if not self.klippy_ready:
            return "Klippy disconnected"
        line = _layer_line(entry)
        outcome = "released"
        if ref.hold in hs.handed:
            outcome = "handed"
            line += f" - {hs.handed[ref.hold]}: the print is paused, RESUME when ready"
        more = {}
        if outcome == "released" and entry.get("at_wipe"):
            # captured over the wipe's start: the head stays there for WIPE_Z (no way back)
            more["stay"] = 1
        err = await self._request_quiet("clp_hold/release", ref.args(outcome=outcome, message=line, **more))
        if err:
            if ref.hold in hs.ended:
                return f"ended early: {hs.ended[ref.hold]}"
            await self.fail(f"layer {ref.layer}: the hold had already ended ({err})")
            return "ended by Klipper"
        return "handed to the user" if outcome == "handed" else "released"

    def _log_layer(self, sess: PrintHandle | None, entry: dict, t0: float) -> None:
        entry["hold_s"] = round(time.monotonic() - t0, 4)
        if sess is not None:   # the hold's own print (the last layer's ends the print first)
            sess.layers.append(entry)
        self._publish(entry)

    def _mqtt_layer(self, entry: dict) -> None:
        sess = self.session or self.last_session     # the last layer's release ends its print first
        self.mqtt.layer(entry, sess.filename if sess else None, sess.job_id if sess else None)

    def _publish(self, entry: dict) -> None:
        """Every layer's entry ends here, once, after its hold ended (inspected or not): the
        layer log, `notify_clp_layer`, and each of `layer_listeners`."""
        self.layer_log = (self.layer_log + [entry])[-MAX_LAYER_LOG:]
        self.server.send_event("clp_klipper:clp_layer", dict(entry))
        for fn in list(self.layer_listeners):
            try:
                fn(dict(entry))
            except Exception:  # noqa: BLE001 - a listener never costs the layer
                log.exception("clp_klipper: layer listener")

    # ---- prepare on upload -----------------------------------------------------
    def _hook_uploads(self) -> None:
        from .upload import install_upload_hook
        if not install_upload_hook(self):
            log.warning("clp_klipper: this Moonraker has no upload hook point; prepare_on_upload is off")
            self.errors.append("prepare_on_upload: not supported by this Moonraker version")

    # ---- endpoints ---------------------------------------------------------------
    async def _ep_status(self, web_request) -> dict:
        from .reportweb import without_paths
        return without_paths(self._status(), self.data_path, self.opts.report_path)

    def _status(self) -> dict:
        st = self.kstate.get(HOLD_OBJ, {})
        sess = self.session or self.last_session
        holding = self.hs.status()
        layers = sess.layers if sess is not None else []
        return {
            "enabled": self.enabled,
            "klippy_ready": self.klippy_ready,
            "macros_loaded": STATE_OBJ in self.klippy_objects,
            "hold_extra_loaded": HOLD_OBJ in self.klippy_objects,
            "camera": self.opts.camera,
            "prepare_on_upload": self.opts.prepare_on_upload,
            "watchdog_timeout": self.hold_timeout,
            "holding": holding,
            "print": None if sess is None else {
                "filename": sess.filename, "active": not sess.closed, "report": os.path.basename(sess.report_dir),
                "report_url": report_url(sess.job_id) if sess.job_id else "/server/clp/report.html",
                "job_id": sess.job_id, "error": sess.error, "layers": len(layers),
                "preflight": sess.preflight,
                "corrected_layers": sum(1 for e in layers if e.get("corrected")),
            },
            "last_layer": self.layer_log[-1] if self.layer_log else None,
            "hold_state": {k: st.get(k) for k in ("enabled", "holds", "held", "skipped", "no_controller", "declined",
                                                  "watchdog", "ended_early", "last_outcome")},
            "webcam": self.webcam.status(),
            "worker": self._worker_status(),
            "prepared_uploads": self.prepared[-20:],
            "mqtt": self.mqtt.state(),
            "errors": self.errors[-10:],
        }

    def _worker_status(self) -> dict:
        w = self.pool.current
        return {"pid": w.pid if w is not None and w.alive else None,
                "rss_mb": round(w.rss_mb() or 0.0, 1) if w is not None and w.alive else None,
                "peak_rss_mb": round(self.pool.peak_rss_mb, 1), "starts": self.pool.starts,
                "memory_mb": self.opts.worker_memory_mb, "layer_timeout": self.opts.worker_layer_timeout,
                "lost": self.pool.losses[-5:]}

    async def _ep_enable(self, web_request) -> dict:
        on = web_request.get_boolean("enabled")
        self.enabled = bool(on)
        await self.db.insert("enabled", self.enabled)
        pushed = False
        if self.klippy_ready:
            try:
                pushed = await self._push_settings()
            except Exception as exc:  # noqa: BLE001
                await self.fail(f"could not set inspection {'on' if on else 'off'} in Klipper: {exc} (applied when Klippy is ready)")
            await self.console(f"layer inspection {'enabled' if on else 'disabled'} (from the next layer)")
        return {"enabled": self.enabled, "applied_to_klipper": pushed}

    def report_folder(self, job_id: str | None) -> str | None:
        root = self.opts.report_path
        if job_id:
            d = self.reports.get(job_id) or self.reports.get(job_id.upper())
            return os.path.join(root, d) if d else None
        sess = self.session or self.last_session
        if sess is not None:
            return sess.report_dir
        try:
            dirs = sorted(d for d in os.listdir(root) if os.path.isfile(os.path.join(root, d, "report.json")))
        except OSError:
            return None
        return os.path.join(root, dirs[-1]) if dirs else None

    async def _ep_report(self, web_request) -> dict:
        job_id = web_request.get_str("job_id", None)
        d = self.report_folder(job_id)
        sess = self.session
        if sess is not None and d == sess.report_dir and sess.has_controller and sess.opened:
            try:
                rep = await self.pool.call("report", deadline=30.0, sid=sess.sid)
            except WorkerLost as exc:
                raise self.server.error(f"the image worker {exc}: try again", 503) from None
            if rep is not None:
                return {"report_dir": d, "job_id": sess.job_id, "live": True, "report": rep}
        if not d or not os.path.exists(os.path.join(d, "report.json")):
            raise self.server.error(f"no clp report{' for job ' + job_id if job_id else ''} yet", 404)
        rep = await self.eventloop.run_in_thread(_read_json, os.path.join(d, "report.json"))
        meta = {}
        if os.path.exists(os.path.join(d, "moonraker.json")):
            meta = await self.eventloop.run_in_thread(_read_json, os.path.join(d, "moonraker.json"))
        return {"report_dir": d, "job_id": meta.get("job_id"), "live": False, "report": rep}

    def _register_image_endpoint(self) -> None:
        from .images import register_image_endpoint
        register_image_endpoint(self)


class _NotInspected(Exception):
    """The layer is held but not inspected (the session failed while the hold waited)."""


def _layer_line(e: dict) -> str:
    """The console line for one layer."""
    head = f"layer {e['layer']}"
    if e.get("error"):
        return f"{head}: not judged ({e['error']})"
    if e.get("skipped"):
        return f"{head}: not inspected ({e['skipped']})"
    if not e.get("judged"):
        return f"{head}: not judged"
    n = e.get("defects_before")
    if e.get("corrected"):
        return f"{head}: {_defects(n)}, ironed x{e.get('passes')}, {e.get('defects_after')} left"
    return f"{head}: {_defects(n)}, clean"


def _defects(n) -> str:
    return "1 defect" if n == 1 else f"{n} defects"


def ping_limit(watchdog_timeout: float) -> float:
    """How long the image worker may not answer a ping: well inside Klipper's watchdog, never under 3 s."""
    return max(3.0, min(10.0, watchdog_timeout / 3.0))


def _read_json(path: str) -> dict:
    with open(path, "r", encoding="utf-8") as fh:
        return json.load(fh)
