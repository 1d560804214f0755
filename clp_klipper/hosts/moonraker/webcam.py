"""The `clp` webcam: the last inspected layer, in Mainsail's and Fluidd's webcam panel.

The print's session renders each inspected layer once (report/snapshot.py) into
`<data_path>/clp/webcam/<webcam_name>.jpg`; this module only serves bytes from that file
(no numpy, no OpenCV here): GET /server/clp/webcam/snapshot (and .../stream, the same
still: Moonraker requires a stream_url; the `mjpegstreamer-adaptive` service polls the
snapshot). While no print is inspected it serves the placeholder shipped beside it.
Like camera streams, these answer without authorisation (an `<img>` sends no token);
`webcam_require_auth: True` puts them behind Moonraker's authorisation.

The entry in Moonraker's webcam database is made the way `POST /server/webcams/item`
makes one, through the webcam component, with relative URLs (the browser resolves them
against the page's host). It is never the first camera, because moonraker-timelapse
without `camera:` takes the first one:
* Moonraker lists `[webcam]` config sections first, then database entries in the order of
  their uid (the database's key order) at start, new ones appended while it runs. The entry
  gets a uid that sorts after every random (uuid4) uid, and is moved behind an entry a user
  adds while Moonraker runs;
* when it would be the only camera and moonraker-timelapse is loaded without `camera:`
  naming another, it is not added (or taken away) until the user has a camera of their own.
A user who deletes the entry keeps it deleted (POST /server/clp/webcam action=add brings it
back); a user who edits it keeps the edit. Each is said once on the console and in the log.
`webcam: False` removes the entry; install/uninstall.sh removes it too.
"""
from __future__ import annotations

import asyncio
import logging
import os
import uuid
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from .component import ClpKlipper

log = logging.getLogger("clp_klipper")

UID_PREFIX = "ffffffff-ffff-ffff-ffff-"   # sorts after every uuid4 (its third group starts with 4)
SNAPSHOT = "/server/clp/webcam/snapshot"
STREAM = "/server/clp/webcam/stream"
IDLE_JPEG = os.path.join(os.path.dirname(__file__), "webcam_idle.jpg")
# the fields clp writes (database names, as the webcam component stores them)
OWNED = ("name", "service", "targetFps", "targetFpsIdle", "urlStream", "urlSnapshot", "enabled", "icon",
         "aspectRatio", "flipX", "flipY", "rotation", "location")


def webcam_uid(instance_uuid: str | None, name: str) -> str:
    ns = uuid.UUID(instance_uuid) if instance_uuid else uuid.NAMESPACE_URL
    return UID_PREFIX + uuid.uuid5(ns, f"clp_klipper.webcam.{name}").hex[-12:]


class ClpWebcam:
    def __init__(self, comp: "ClpKlipper") -> None:
        self.comp = comp
        self.server = comp.server
        self.opts = comp.opts
        self.name = self.opts.webcam_name
        self.uid = webcam_uid(self.server.get_app_args().get("instance_uuid"), self.name)
        self.state: dict[str, Any] = {}       # kept in clp's database namespace under "webcam"
        self.message = ""                     # why the entry is as it is (status, once on the console)
        self._pending: list[str] = []
        # One change at a time: a sync awaits the database between reading the entry and saving
        # its status, and the webcam events of a user's edit (or of our own writes) come meanwhile.
        # Interleaved, an `_add` still writing could mark "registered" after another sync had
        # taken the entry away, and the next one took that for a user's delete.
        self._lock = asyncio.Lock()
        with open(IDLE_JPEG, "rb") as fh:
            self.idle = fh.read()
        self._register_endpoints()
        self.server.register_event_handler("webcam:webcams_changed", self._on_changed)

    # ---- serving ---------------------------------------------------------------
    def _register_endpoints(self) -> None:
        from moonraker.common import RequestType, TransportType  # only inside Moonraker
        for path in (SNAPSHOT, STREAM):
            self.server.register_endpoint(path, RequestType.GET, self._ep_snapshot, transports=TransportType.HTTP,
                                          wrap_result=False, content_type="image/jpeg",
                                          auth_required=self.opts.webcam_require_auth)
        self.server.register_endpoint("/server/clp/webcam", RequestType.POST, self._ep_webcam)

    def _current_file(self) -> str | None:
        """The layer image of the print being inspected (None when idle or not yet rendered)."""
        sess = self.comp.session
        path = self.opts.webcam_file
        if sess is None or sess.closed or not path:
            return None
        try:
            return path if os.path.getmtime(path) >= sess.started else None
        except OSError:
            return None

    async def _ep_snapshot(self, web_request) -> bytes:
        path = self._current_file()
        if path is None:
            return self.idle
        try:
            return await self.comp.eventloop.run_in_thread(_read, path)
        except OSError:
            return self.idle

    async def _ep_webcam(self, web_request) -> dict:
        """action=add: (re)create the entry (after a user deleted it, or dropped edits);
        action=remove: delete it (until action=add)."""
        action = web_request.get_str("action", "add").lower()
        if action not in ("add", "remove"):
            raise self.server.error(f"action must be add or remove, got {action!r}", 400)
        if self._manager() is None:
            raise self.server.error("Moonraker's webcam component is not loaded", 503)
        async with self._lock:
            if action == "remove":
                self._say("the clp webcam entry was removed: POST /server/clp/webcam action=add brings it back")
                await self._delete(mark="removed")
            else:
                self.state.pop("status", None)
                self.state.pop("written", None)
                await self.sync(force=True)
        return self.status()

    def status(self) -> dict:
        return {"name": self.name, "enabled": self.opts.webcam, "status": self.state.get("status", "absent"),
                "message": self.message, "snapshot_url": SNAPSHOT, "auth_required": self.opts.webcam_require_auth,
                "showing": "layer" if self._current_file() else "placeholder"}

    # ---- the database entry ------------------------------------------------------
    def _manager(self):
        return self.server.lookup_component("webcam", None)

    def _desired(self) -> dict:
        fps = int(self.opts.webcam_fps)
        return {"name": self.name, "service": "mjpegstreamer-adaptive", "targetFps": fps, "targetFpsIdle": fps,
                "urlStream": STREAM, "urlSnapshot": SNAPSHOT, "enabled": True, "icon": "mdiPrinter3dNozzle",
                "aspectRatio": "4:3", "flipX": False, "flipY": False, "rotation": 0, "location": "nozzle"}

    async def component_init(self) -> None:
        self.state = dict(await self.comp.db.get("webcam", {}) or {})
        try:
            async with self._lock:
                await self.sync()
        except Exception as exc:  # noqa: BLE001 - a webcam entry never keeps clp from loading
            self.message = f"the clp webcam entry could not be set up: {exc}"
            log.exception("clp_klipper: %s", self.message)

    async def _on_changed(self, *args) -> None:
        try:
            async with self._lock:
                await self.sync()
        except Exception:  # noqa: BLE001 - only the UI's list is affected
            log.exception("clp_klipper: webcam entry check failed")

    def _ours(self, cams: dict):
        return next((c for c in cams.values() if getattr(c, "uid", None) == self.uid), None)

    def _others(self, cams: dict) -> list:
        return [c for c in cams.values() if getattr(c, "uid", None) != self.uid]

    def _timelapse_would_take_it(self, cams: dict) -> bool:
        """moonraker-timelapse takes the first webcam unless its `camera:` names one: with no
        camera of the user's, ours would be its camera."""
        tl = self.server.lookup_component("timelapse", None)
        if tl is None:
            return False
        named = str((getattr(tl, "config", None) or {}).get("camera") or "")
        if named == self.name:
            return False            # the user chose clp's image for the timelapse
        # ours is always last: it is timelapse's camera only when it is the only one
        return not self._others(cams)

    async def sync(self, force: bool = False) -> None:
        """Bring the entry to what the options, the user's edits and the other cameras allow
        (callers hold `_lock`)."""
        mgr = self._manager()
        if mgr is None:
            self.message = "Moonraker's webcam component is not loaded: no clp webcam entry"
            return
        cams = mgr.get_webcams()
        ours = self._ours(cams)
        st = self.state.get("status")
        if not self.opts.webcam:
            if ours is not None:
                await self._delete(mark="off")
            elif st != "off":
                await self._save_state("off")
            self.message = "webcam: False in [clp_klipper]: no clp webcam entry"
            return
        if st == "off":             # enabled again
            st = None
            self.state.pop("written", None)
        if ours is None:
            if st in ("registered", "edited") and not force:
                self._say(f"the clp webcam entry '{self.name}' was deleted in the UI: it is not added again "
                          "(POST /server/clp/webcam action=add brings it back)")
                await self._save_state("deleted")
                return
            if st in ("deleted", "removed") and not force:
                return
            clash = cams.get(self.name)
            if clash is not None:
                if st != "name taken":
                    self._say(f"a webcam named '{self.name}' is already there ({getattr(clash, 'source', '?')}): "
                              "clp's image is not listed; set another webcam_name in [clp_klipper]")
                    await self._save_state("name taken")
                return
            if self._timelapse_would_take_it(cams):
                if st != "waiting":
                    self._say("the clp webcam is not listed yet: it would be the only webcam, and "
                              "moonraker-timelapse without `camera:` records the first one; it is added "
                              "when you have a webcam of your own (or set `camera:` in [timelapse])")
                    await self._save_state("waiting")
                return
            await self._add(mgr)
            return
        written = self.state.get("written") or {}
        now = _fields(ours)
        if written and now != written:
            if st != "edited":
                self._say(f"the clp webcam entry '{ours.name}' was edited in the UI: your settings are kept")
                await self._save_state("edited")
            self._keep_last(cams, ours)
            return
        if self._timelapse_would_take_it(cams):
            self._say("the clp webcam entry was taken away: it is the only webcam now, and moonraker-timelapse "
                      "without `camera:` would record it; it comes back with a webcam of your own")
            await self._delete(mark="waiting")
            return
        if st != "registered" or now != self._desired():
            await self._add(mgr, existing=ours)     # an option changed (fps, ...): the entry follows
            return
        self._keep_last(cams, ours)

    async def _add(self, mgr, existing=None) -> None:
        from moonraker.components.webcam import WebCam
        data = self._desired()
        cam = WebCam.from_database(self.server, dict(data, uid=self.uid))
        cams = mgr.get_webcams()
        if existing is not None:
            cams.pop(existing.name, None)
        cams[cam.name] = cam          # last, behind every camera of the user's
        db = self.server.lookup_component("database")
        stored = {k: data[k] for k in OWNED}
        stored["extra_data"] = {}
        await db.insert_item("webcams", self.uid, stored)
        self.state["written"] = _fields(cam)
        await self._save_state("registered")
        self.message = f"listed as webcam '{self.name}' ({SNAPSHOT})"
        log.info("clp_klipper: webcam entry '%s' written (uid %s)", self.name, self.uid)
        self._changed(mgr)

    async def _delete(self, mark: str) -> None:
        mgr = self._manager()
        if mgr is None:
            return
        ours = self._ours(mgr.get_webcams())
        await self._save_state(mark)    # before the change event comes back: not taken for a user's delete
        if ours is not None:
            mgr.get_webcams().pop(ours.name, None)
        db = self.server.lookup_component("database")
        try:
            await db.delete_item("webcams", self.uid)
        except Exception:  # noqa: BLE001 - not in the database: nothing to delete
            pass
        self._changed(mgr)

    def _keep_last(self, cams: dict, ours) -> None:
        """A camera added while Moonraker runs is appended after ours: move ours behind it."""
        names = list(cams)
        if names and names[-1] != ours.name:
            cams.pop(ours.name, None)
            cams[ours.name] = ours
            self._changed(self._manager())

    def _changed(self, mgr) -> None:
        self.server.send_event("webcam:webcams_changed", {"webcams": [c.as_dict() for c in mgr.get_webcams().values()]})

    async def _save_state(self, status: str) -> None:
        self.state["status"] = status
        await self.comp.db.insert("webcam", self.state)

    def _say(self, msg: str) -> None:
        self.message = msg
        log.info("clp_klipper: %s", msg)
        if self.comp.klippy_ready:
            self.comp.spawn(self.comp.console(f"clp: {msg}"))
        else:
            self._pending.append(msg)       # said when Klippy is ready

    def klippy_ready(self) -> None:
        pending, self._pending = self._pending, []
        for msg in pending:
            self.comp.spawn(self.comp.console(f"clp: {msg}"))


def _fields(cam) -> dict:
    """A webcam's fields in the database's names (what an edit can change)."""
    d = cam.as_dict()
    names = {"name": "name", "service": "service", "target_fps": "targetFps", "target_fps_idle": "targetFpsIdle",
             "stream_url": "urlStream", "snapshot_url": "urlSnapshot", "enabled": "enabled", "icon": "icon",
             "aspect_ratio": "aspectRatio", "flip_horizontal": "flipX", "flip_vertical": "flipY",
             "rotation": "rotation", "location": "location"}
    return {db: d.get(m) for m, db in names.items()}


def _read(path: str) -> bytes:
    with open(path, "rb") as fh:
        return fh.read()
