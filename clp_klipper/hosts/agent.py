"""`clp agent`: the [clp_klipper] component run outside Moonraker, as a Moonraker agent.

The same component (hosts/moonraker/component.py: the layer handshake, the
controller on its worker thread, preflight, the report) is driven through a thin
transport: the few Moonraker objects it uses (klippy_apis, file_manager, the
database, endpoints, events) backed by Moonraker's websocket JSON-RPC:

* klippy_apis.run_gcode / query_objects / subscribe_objects / get_object_list
  -> printer.gcode.script / printer.objects.query / printer.objects.subscribe
     (notify_status_update) / printer.objects.list;
* Klippy's state -> server.info, notify_klippy_ready / _disconnected / _shutdown;
  console lines -> notify_gcode_response; job history -> notify_history_changed;
* the print's file -> downloaded over HTTP (/server/files/gcodes/...) before the
  component sees the print (the agent may run on another machine);
* the database -> a JSON file in the agent's data folder;
* the endpoints -> agent methods (status, enable, report, image) that Moonraker
  forwards from POST /server/extensions/request {agent, method, arguments};
* notify_clp_layer -> connection.send_event (event "clp_layer").

When Moonraker goes away the component sees Klippy disconnected (its layer fails
and is recorded; the [clp_hold] extra's watchdog ends the hold); the agent reconnects and
picks up at the next hold. Files must be prepared (`clp prepare`) beforehand:
an agent cannot rewrite uploads.
"""
from __future__ import annotations

import asyncio
import base64
import itertools
import json
import logging
import os
import time
import urllib.parse
from typing import Any, Callable

log = logging.getLogger("clp_klipper.agent")

AGENT_NAME = "clp_klipper"
VERSION = "0.1"


class AgentError(Exception):
    """An error answered to Moonraker (server.error in the component)."""

    def __init__(self, message: str, status_code: int = 400):
        super().__init__(message)
        self.status_code = status_code


class ConfigError(Exception):
    pass


class Disconnected(ConnectionError):
    pass


class Refused(RuntimeError):
    """Moonraker answered the identify with an error (a wrong API key, ...)."""


# ---------------------------------------------------------------- Moonraker objects
class AgentConfig:
    """The [clp_klipper] options from the command line (Moonraker's ConfigHelper calls)."""

    error = ConfigError

    def __init__(self, server: "AgentServer", options: dict[str, str]):
        self.server = server
        self.options = {k: str(v) for k, v in options.items()}

    def get_server(self) -> "AgentServer":
        return self.server

    def _num(self, key, default, conv, minval=None, maxval=None):
        if key not in self.options:
            return default
        try:
            v = conv(self.options[key])
        except ValueError:
            raise ConfigError(f"option {key!r}: {self.options[key]!r} is not a number") from None
        if (minval is not None and v < minval) or (maxval is not None and v > maxval):
            raise ConfigError(f"option {key!r}: {v} is outside {minval}..{maxval}")
        return v

    def get(self, key: str, default: Any = None) -> Any:
        return self.options.get(key, default)

    def getint(self, key, default=None, minval=None, maxval=None):
        return self._num(key, default, int, minval, maxval)

    def getfloat(self, key, default=None, minval=None, maxval=None):
        return self._num(key, default, float, minval, maxval)

    def getboolean(self, key, default=None):
        if key not in self.options:
            return default
        v = self.options[key].strip().lower()
        if v in ("1", "true", "yes", "on"):
            return True
        if v in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"option {key!r}: {self.options[key]!r} is not true/false")


class _EventLoop:
    def __init__(self, loop: asyncio.AbstractEventLoop):
        self.asyncio_loop = loop

    def create_task(self, coro) -> asyncio.Task:
        return self.asyncio_loop.create_task(coro)

    async def run_in_thread(self, fn, *args):
        return await asyncio.to_thread(fn, *args)


class _Done:
    """What Moonraker's database insert returns: awaitable, or ignored."""

    def __await__(self):
        if False:  # pragma: no cover - makes this a generator
            yield
        return None


class JsonDatabase:
    def __init__(self, path: str):
        self.path = path
        try:
            with open(path, "r", encoding="utf-8") as fh:
                self.data = json.load(fh)
        except (OSError, ValueError):
            self.data = {}

    async def get(self, key: str, default: Any = None) -> Any:
        return self.data.get(key, default)

    def insert(self, key: str, value: Any) -> _Done:
        self.data[key] = value
        tmp = self.path + ".tmp"
        try:
            with open(tmp, "w", encoding="utf-8") as fh:
                json.dump(self.data, fh, default=str)
            os.replace(tmp, self.path)
        except OSError as exc:
            log.warning("agent database %s not written: %s", self.path, exc)
        return _Done()


class _DatabaseComponent:
    def __init__(self, folder: str):
        self.folder = folder

    def register_local_namespace(self, name: str) -> JsonDatabase:
        return JsonDatabase(os.path.join(self.folder, f"{name}.json"))


class _FileManager:
    def __init__(self, folder: str):
        self.folder = folder

    def get_directory(self, root: str = "gcodes") -> str:
        return self.folder


class KlippyApis:
    """klippy_apis over the websocket (the calls the component makes)."""

    def __init__(self, link: "Link"):
        self.link = link
        self.status_cb: Callable[[dict, float], None] | None = None

    async def run_gcode(self, script: str, default: Any = None) -> str:
        return await self.link.call("printer.gcode.script", {"script": script}, timeout=None)

    async def query_objects(self, objects: dict, default: Any = None) -> dict:
        res = await self.link.call("printer.objects.query", {"objects": objects})
        return res.get("status", {})

    async def subscribe_objects(self, objects: dict, callback=None, default: Any = None) -> dict:
        self.status_cb = callback
        res = await self.link.call("printer.objects.subscribe", {"objects": objects})
        status = res.get("status", {})
        await self.link.agent.fetch_print_file(status)
        return status

    async def get_object_list(self, default: Any = None) -> list:
        try:
            res = await self.link.call("printer.objects.list", {})
        except Exception:  # noqa: BLE001
            if default is not None:
                return default
            raise
        return res.get("objects", [])


class KlippyConnection:
    """klippy_connection's request(): a Klippy endpoint (clp_hold/...) as Moonraker passes it on
    to clients (JSON-RPC `printer.<endpoint with dots>`)."""

    def __init__(self, link: "Link"):
        self.link = link

    async def clp_request(self, endpoint: str, params: dict) -> Any:
        return await self.link.call("printer." + endpoint.strip("/").replace("/", "."), params, timeout=None)


class AgentServer:
    """The `server` the component talks to."""

    error = AgentError

    def __init__(self, agent: "Agent"):
        self.agent = agent
        self.events: dict[str, list[Callable]] = {}
        self.endpoints: dict[str, Callable] = {}
        self.remote_methods: dict[str, Callable] = {}
        self.warnings: list[str] = []
        self.components = {
            "klippy_apis": KlippyApis(agent.link),
            "klippy_connection": KlippyConnection(agent.link),
            "file_manager": _FileManager(agent.gcode_dir),
            "database": _DatabaseComponent(agent.data_dir),
        }

    def get_event_loop(self) -> _EventLoop:
        return _EventLoop(asyncio.get_running_loop())

    def get_app_args(self) -> dict:
        return {"data_path": self.agent.data_dir, "port": self.agent.http_port}

    def get_host_info(self) -> dict:
        return {"port": self.agent.http_port}

    def lookup_component(self, name: str, default: Any = None) -> Any:
        return self.components.get(name, default)

    def register_endpoint(self, path: str, methods, handler, **_kw) -> None:
        self.endpoints[path.rstrip("/").rsplit("/", 1)[-1]] = handler

    def register_remote_method(self, name: str, fn: Callable) -> None:
        """Registered with Moonraker (connection.register_remote_method) at every connect."""
        self.remote_methods[name] = fn

    def register_notification(self, name: str, *_a) -> None:
        pass

    def register_event_handler(self, name: str, fn: Callable) -> None:
        self.events.setdefault(name, []).append(fn)

    def add_warning(self, msg: str) -> None:
        self.warnings.append(msg)
        log.warning("%s", msg)

    def send_event(self, name: str, *args) -> None:
        if name == "clp_klipper:clp_layer":
            self.agent.link.notify("connection.send_event", {"event": "clp_layer", "data": args[0] if args else None})
        self.fire(name, *args)

    def fire(self, name: str, *args) -> None:
        for fn in self.events.get(name, []):
            try:
                res = fn(*args)
                if asyncio.iscoroutine(res):
                    self.agent.component.spawn(res)
            except Exception:  # noqa: BLE001
                log.exception("event handler for %s", name)


_MISSING = object()


class WebRequest:
    """The endpoint handlers' view of an agent method's arguments."""

    def __init__(self, args: Any):
        self.args = args if isinstance(args, dict) else {}

    def _get(self, key, default, conv):
        if key not in self.args:
            if default is _MISSING:
                raise AgentError(f"argument {key!r} is required")
            return default
        try:
            return conv(self.args[key])
        except (TypeError, ValueError):
            raise AgentError(f"argument {key!r}: bad value {self.args[key]!r}") from None

    def get_str(self, key, default=_MISSING):
        return self._get(key, default, str)

    def get_int(self, key, default=_MISSING):
        return self._get(key, default, int)

    def get_boolean(self, key, default=_MISSING):
        def conv(v):
            if isinstance(v, bool):
                return v
            s = str(v).strip().lower()
            if s in ("true", "1", "yes", "on"):
                return True
            if s in ("false", "0", "no", "off"):
                return False
            raise ValueError(v)
        return self._get(key, default, conv)



# ---------------------------------------------------------------- the websocket link
class Link:
    """One JSON-RPC websocket to Moonraker at a time; calls fail at once when it drops."""

    def __init__(self, agent: "Agent"):
        self.agent = agent
        self.ws = None
        self.ids = itertools.count(1)
        self.pending: dict[int, asyncio.Future] = {}

    @property
    def up(self) -> bool:
        return self.ws is not None

    async def call(self, method: str, params: dict | None = None, timeout: float | None = 30.0) -> Any:
        if self.ws is None:
            raise Disconnected("not connected to Moonraker")
        rid = next(self.ids)
        fut = asyncio.get_running_loop().create_future()
        self.pending[rid] = fut
        try:
            await self.ws.send(json.dumps({"jsonrpc": "2.0", "method": method, "params": params or {}, "id": rid}))
            return await (asyncio.wait_for(fut, timeout) if timeout else fut)
        finally:
            self.pending.pop(rid, None)

    def notify(self, method: str, params: dict) -> None:
        if self.ws is None:
            return
        ws = self.ws
        asyncio.get_running_loop().create_task(self._send_quiet(ws, {"jsonrpc": "2.0", "method": method, "params": params,
                                                                    "id": next(self.ids)}))

    @staticmethod
    async def _send_quiet(ws, msg) -> None:
        try:
            await ws.send(json.dumps(msg, default=str))
        except Exception:  # noqa: BLE001 - the link is going away
            pass

    def resolve(self, msg: dict) -> bool:
        fut = self.pending.get(msg.get("id"))
        if fut is None or fut.done():
            return False
        if "error" in msg:
            err = msg["error"] or {}
            fut.set_exception(RuntimeError(err.get("message", str(err))))
        else:
            fut.set_result(msg.get("result"))
        return True

    def drop(self) -> None:
        self.ws = None
        for fut in list(self.pending.values()):
            if not fut.done():
                fut.set_exception(Disconnected("Moonraker connection lost"))
        self.pending.clear()


# ---------------------------------------------------------------- the agent
class Agent:
    def __init__(self, ws_url: str, options: dict[str, str], data_dir: str, api_key: str | None = None,
                 reconnect_s: float = 1.0):
        self.ws_url = ws_url
        u = urllib.parse.urlparse(ws_url)
        self.http_url = f"{'https' if u.scheme == 'wss' else 'http'}://{u.netloc}"
        self.http_port = u.port or (443 if u.scheme == "wss" else 80)
        self.api_key = api_key
        self.data_dir = os.path.abspath(os.path.expanduser(data_dir))
        self.gcode_dir = os.path.join(self.data_dir, "gcodes")
        os.makedirs(self.gcode_dir, exist_ok=True)
        self.reconnect_s = reconnect_s
        self.options = dict(options)
        self.options["prepare_on_upload"] = "False"     # uploads happen inside Moonraker, not here
        self.options.setdefault("report_path", os.path.join(self.data_dir, "reports"))
        self.link = Link(self)
        self.server: AgentServer | None = None
        self.component = None
        self.connects = 0
        self.connected_at: float | None = None
        self.disconnected_at: float | None = None
        self.fetched: dict[str, float] = {}
        self._queue: asyncio.Queue | None = None
        self._stop: asyncio.Event | None = None
        self._closed = False
        self.refused: str | None = None
        self._unreachable_said: float | None = None    # when "not reachable" was last said
        self.remote_gcodes: str | None = None     # Moonraker's gcodes folder (Klipper's file paths are in it)
        self._fetching: asyncio.Lock | None = None

    # ---- set-up ----------------------------------------------------------
    def build(self) -> None:
        self.server = AgentServer(self)
        config = AgentConfig(self.server, self.options)
        try:
            self.component = AgentComponent(config, self)
        except ConfigError as exc:
            from ..errors import ClpError
            raise ClpError(f"[clp_klipper] {exc}") from None

    async def run(self, stop: asyncio.Event | None = None) -> None:
        """Connect, serve, reconnect until `stop` is set."""
        import websockets

        self._stop = stop or asyncio.Event()
        if self.component is None:
            self.build()          # inside the loop: the component takes the running loop
        await self.component.component_init()
        headers = {"X-Api-Key": self.api_key} if self.api_key else None
        while not self._stop.is_set():
            try:
                async with websockets.connect(self.ws_url, additional_headers=headers, open_timeout=10,
                                              max_size=64 * 1024 * 1024, ping_interval=5, ping_timeout=10) as ws:
                    await self._serve(ws)
            except (OSError, asyncio.TimeoutError, websockets.exceptions.WebSocketException) as exc:
                self._say_unreachable(exc)
            except Disconnected:
                pass
            except Refused as exc:
                if str(exc) != self.refused:
                    log.error("clp agent: Moonraker at %s refused the agent: %s%s", self.ws_url, exc,
                              " (check --api-key)" if "key" in str(exc).lower() or "auth" in str(exc).lower() else "")
                self.refused = str(exc)
            if self.link.up or self.connected_at is not None:
                self._lost()
            try:
                await asyncio.wait_for(self._stop.wait(), self.reconnect_s)
            except asyncio.TimeoutError:
                pass
        if not self._closed:
            self._closed = True
            await self.component.close()

    def _say_unreachable(self, exc: Exception, every_s: float = 60.0) -> None:
        """Said once as a warning (seen without -v), then once a minute while it lasts."""
        now = time.monotonic()
        if self._unreachable_said is None or now - self._unreachable_said >= every_s:
            log.warning("clp agent: Moonraker at %s not reachable (%s); retrying every %g s", self.ws_url, exc,
                        self.reconnect_s)
            self._unreachable_said = now
        else:
            log.info("clp agent: Moonraker at %s not reachable (%s)", self.ws_url, exc)

    def _lost(self) -> None:
        was_up = self.link.up
        self.link.drop()
        if was_up:
            self.disconnected_at = time.monotonic()
            log.warning("clp agent: Moonraker connection lost; reconnecting")
            self.server.fire("server:klippy_disconnect")

    async def _serve(self, ws) -> None:
        self.link.ws = ws
        self._queue = asyncio.Queue()
        reader = asyncio.get_running_loop().create_task(self._read(ws))
        worker = asyncio.get_running_loop().create_task(self._dispatch())
        stopper = asyncio.get_running_loop().create_task(self._stop.wait())
        try:
            ident = {"client_name": AGENT_NAME, "version": VERSION, "type": "agent",
                     "url": "https://github.com/clp-klipper/clp-klipper"}
            if self.api_key:
                ident["api_key"] = self.api_key
            for attempt in range(20):
                try:
                    await self.link.call("server.connection.identify", ident, timeout=10)
                    break
                except RuntimeError as exc:      # the old connection is still registered: wait for Moonraker to drop it
                    if "already registered" not in str(exc) or attempt == 19:
                        raise Refused(str(exc)) from None
                    await asyncio.sleep(0.5)
            for name in self.server.remote_methods:
                await self.link.call("connection.register_remote_method", {"method_name": name}, timeout=10)
            self.connects += 1
            self.connected_at = time.monotonic()
            self._unreachable_said = None
            log.info("clp agent: connected to %s", self.ws_url)
            info = await self.link.call("server.info", {})
            if (info or {}).get("klippy_state") == "ready":
                self._queue.put_nowait(("event", "server:klippy_ready", ()))
            await asyncio.wait([reader, stopper], return_when=asyncio.FIRST_COMPLETED)
            if stopper.done() and not self._closed:
                # still connected: tell the macros we are gone (no more holds) and write the report
                self._closed = True
                await self.component.close()
        finally:
            for t in (reader, worker, stopper):
                t.cancel()
            self._lost()

    async def _read(self, ws) -> None:
        async for raw in ws:
            try:
                msg = json.loads(raw)
            except ValueError:
                continue
            if "method" not in msg:
                self.link.resolve(msg)
            elif msg["method"] in self.server.remote_methods:
                # a Klipper remote method (the hold's start): at once, not behind status updates
                try:
                    params = msg.get("params") or {}
                    self.server.remote_methods[msg["method"]](**(params if isinstance(params, dict) else {}))
                except Exception:  # noqa: BLE001
                    log.exception("clp agent: remote method %s", msg["method"])
            elif "id" in msg and msg["id"] is not None:
                # a request from Moonraker (an agent method): answered on its own task
                asyncio.get_running_loop().create_task(self._answer(msg))
            else:
                self._queue.put_nowait(("notify", msg["method"], msg.get("params") or []))

    async def _dispatch(self) -> None:
        """Notifications in order (a print's file is fetched before its status is passed on)."""
        while True:
            kind, name, params = await self._queue.get()
            try:
                if kind == "event":
                    await self._fire_and_wait(name)
                elif name == "notify_status_update":
                    status = params[0] if params else {}
                    await self.fetch_print_file(status)
                    cb = self.server.components["klippy_apis"].status_cb
                    if cb is not None:
                        cb(status, params[1] if len(params) > 1 else time.monotonic())
                elif name == "notify_klippy_ready":
                    await self._fire_and_wait("server:klippy_ready")
                elif name in ("notify_klippy_disconnected", "notify_klippy_shutdown"):
                    self.server.fire("server:klippy_disconnect" if name.endswith("disconnected") else "server:klippy_shutdown")
                elif name == "notify_gcode_response":
                    for line in params:
                        self.server.fire("server:gcode_response", line)
                elif name == "notify_history_changed":
                    for evt in params:
                        self.server.fire("history:history_changed", evt)
            except Exception:  # noqa: BLE001 - one bad message must not stop the agent
                log.exception("clp agent: handling %s", name)

    async def _fire_and_wait(self, name: str) -> None:
        for fn in self.server.events.get(name, []):
            res = fn()
            if asyncio.iscoroutine(res):
                await res

    async def fetch_print_file(self, status: dict) -> None:
        """Download the file being printed (once per upload) before the component opens it."""
        name = ((status or {}).get("print_stats") or {}).get("filename")
        if not name:
            return
        if self._fetching is None:
            self._fetching = asyncio.Lock()
        async with self._fetching:       # a hold's start and a status update may ask at once
            await self._fetch(name)

    async def learn_gcodes_root(self) -> None:
        """Where Moonraker keeps the G-code files: the [clp_hold] extra names the file printed
        by Klipper's path, the agent downloads it by its name in that folder."""
        try:
            roots = await self.link.call("server.files.roots", {})
            self.remote_gcodes = next((r.get("path") for r in roots or [] if r.get("name") == "gcodes"), None)
        except Exception as exc:  # noqa: BLE001 - print_stats still names the file (later)
            log.info("clp agent: Moonraker's gcodes folder unknown (%s)", exc)

    async def _fetch(self, name: str) -> None:
        meta_ok = False
        try:
            meta = await self.link.call("server.files.metadata", {"filename": name})
            mtime = float((meta or {}).get("modified") or 0)
            meta_ok = True
        except Exception:  # noqa: BLE001
            mtime = 0.0
        local = os.path.join(self.gcode_dir, name)
        if meta_ok and self.fetched.get(name) == mtime and os.path.exists(local):
            return
        await asyncio.to_thread(self._download, name, local)
        self.fetched[name] = mtime

    def _download(self, name: str, local: str) -> None:
        import urllib.request
        url = f"{self.http_url}/server/files/gcodes/{urllib.parse.quote(name)}"
        req = urllib.request.Request(url, headers={"X-Api-Key": self.api_key} if self.api_key else {})
        os.makedirs(os.path.dirname(local), exist_ok=True)
        tmp = local + ".part"
        with urllib.request.urlopen(req, timeout=120) as resp, open(tmp, "wb") as fh:
            while True:
                chunk = resp.read(1 << 20)
                if not chunk:
                    break
                fh.write(chunk)
        os.replace(tmp, local)

    async def _answer(self, msg: dict) -> None:
        method, rid = msg.get("method"), msg.get("id")
        handler = self.server.endpoints.get(method) if self.server else None
        try:
            if handler is None:
                raise AgentError(f"unknown method {method!r} (the clp agent offers: {', '.join(sorted(self.server.endpoints))})", 404)
            result = await handler(WebRequest(msg.get("params")))
            reply = {"jsonrpc": "2.0", "result": result, "id": rid}
        # Moonraker 0.11 replaces a JSON-RPC error from an agent by "Agent ... RPC error" (HTTP 424)
        # and drops its message: a failure is answered as a result carrying the error instead.
        except AgentError as exc:
            reply = {"jsonrpc": "2.0", "result": {"error": str(exc), "code": exc.status_code}, "id": rid}
        except Exception as exc:  # noqa: BLE001
            reply = {"jsonrpc": "2.0", "result": {"error": f"{type(exc).__name__}: {exc}", "code": 500}, "id": rid}
        if self.link.ws is not None:
            await Link._send_quiet(self.link.ws, reply)


class _NotServed:
    """The webcam / report page parts where nothing serves them (the agent)."""

    def __init__(self, why: str):
        self.why = why

    async def component_init(self) -> None:
        return None

    def klippy_ready(self) -> None:
        return None

    async def announce(self, sess) -> None:
        return None

    def status(self) -> dict:
        return {"status": "not served", "message": self.why}


def _agent_component_class():
    from .moonraker.component import ClpKlipper

    class _AgentComponent(ClpKlipper):
        def __init__(self, config, agent: Agent):
            self._agent = agent
            super().__init__(config)
            self.moonraker_url = agent.http_url

        def _web_parts(self):
            # Moonraker serves the webcam image and the report page from its own process: an
            # agent outside it has no HTTP routes of its own (docs/klipper.md, clp agent).
            return _NotServed("the clp agent serves no webcam"), _NotServed("the clp agent serves no report page")

        def _register_image_endpoint(self) -> None:
            from .moonraker.images import image_for
            comp = self

            async def image(web_request):
                layer, kind, data = await image_for(comp, web_request)
                return {"layer": layer, "kind": kind, "content_type": "image/jpeg",
                        "data": base64.b64encode(data).decode("ascii")}

            self.server.register_endpoint("/server/clp/image", ["GET"], image)

        async def _on_klippy_ready(self) -> None:
            await self._agent.learn_gcodes_root()
            await super()._on_klippy_ready()
            await self._say_controller(True)

        async def _say_controller(self, here: bool) -> None:
            """Tell the [clp_hold] extra whether a controller answers: Moonraker keeps an agent's
            remote method registered with Klippy after the agent left, so without a goodbye every
            layer would wait the extra's start_timeout for an answer that never comes."""
            if "clp_hold" not in self.klippy_objects:
                return
            try:
                await asyncio.wait_for(self.klippy_request("clp_hold/set", {"controller": here}), 3.0)
            except Exception as exc:  # noqa: BLE001 - Klippy or Moonraker going away
                log.info("clp agent: could not tell the extra controller=%s: %s", here, exc)

        async def close(self) -> None:
            if self.klippy_ready:
                await self._say_controller(False)      # said goodbye: no more holds
            await super().close()

        def _on_klippy_gone(self) -> None:
            super()._on_klippy_gone()
            if self.session is not None and not getattr(self.session, "rejoined", None):
                # layers that end while the agent is away go by without a hold: the next
                # hold of this print records them as a gap (rejoin.fill_gap)
                self.session.rejoined = {"layers": [], "started": None}

        def _ensure_session(self, path: str) -> None:
            # Klipper's path of the file is in Moonraker's gcodes folder, not in the agent's
            root = self._agent.remote_gcodes
            if path and root and os.path.isabs(path):
                rel = os.path.relpath(path, root)
                if not rel.startswith(".."):
                    path = rel
            super()._ensure_session(path)

        async def _open_session(self, sess) -> None:
            # the hold can come before print_stats names the file: download it first
            try:
                await self._agent.fetch_print_file({"print_stats": {"filename": sess.filename}})
            except Exception as exc:  # noqa: BLE001 - opening the session says the file is missing
                log.warning("clp agent: could not download %s: %s", sess.filename, exc)
            await super()._open_session(sess)

        async def _ep_status(self, web_request) -> dict:
            out = await super()._ep_status(web_request)
            a = self._agent
            out["agent"] = {"moonraker": a.ws_url, "connected": a.link.up, "connects": a.connects}
            return out

    return _AgentComponent


def AgentComponent(config, agent: Agent):
    return _agent_component_class()(config, agent)
