"""The real Mainsail UI and Moonraker on one origin, as users have them behind nginx.

Mainsail's own nginx config serves the built UI from a folder (`try_files $uri $uri/
/index.html`) and passes /websocket, /printer, /api, /access, /machine and /server to
Moonraker, with the browser's Host header kept (`proxy_set_header Host $http_host`) and
websockets upgraded. This aiohttp app does the same in a thread of the test process:

    with MainsailProxy(dist_dir, stack.url) as proxy:
        page.goto(proxy.url)

With the Host header kept, Moonraker's websocket origin check sees a same-origin
request (no `cors_domains` needed), and relative URLs (a webcam's `snapshot_url`,
say) resolve against the proxy's origin, as they do against a user's printer host.
Every proxied request is recorded (`requests`: method, path with query, status, when).
A user's own camera, which nginx passes on at /webcam/, is a still JPEG here (no camera).

The port matters: Mainsail 2.18 resolves a relative webcam URL against
`http(s)://<hostname>/` without the page's port (its `socket/getHostUrl`), putting the
port back only for URLs under /webcam. A relative URL elsewhere (clp's snapshot, under
/server/) works when the UI is on port 80 (443), as nginx serves it on a user's host, and
not when the UI is on another port. `serve_on_port_80` finds a loopback address to do that.
"""
from __future__ import annotations

import asyncio
import tarfile
import threading
import time
from pathlib import Path

import aiohttp
from aiohttp import web

SHARED = Path(__file__).resolve().parent.parent.parent / "shared"
MAINSAIL_TGZ = SHARED / "mainsail" / "mainsail-v2.18.0-dist.tgz"
PROXIED = ("/websocket", "/printer", "/api", "/access", "/machine", "/server")
# hop-by-hop headers (RFC 9110 7.6.1) and those aiohttp sets itself
HOP = {"connection", "keep-alive", "proxy-authenticate", "proxy-authorization", "te", "trailer",
       "transfer-encoding", "upgrade", "content-length", "content-encoding"}


def unpack_mainsail(dest: Path, tgz: Path = MAINSAIL_TGZ) -> Path:
    """The built UI unpacked into `dest`, with the config.json a Moonraker-backed install
    has (no hostname or port: Mainsail connects to the page's own origin)."""
    dest.mkdir(parents=True, exist_ok=True)
    with tarfile.open(tgz) as t:
        try:
            t.extractall(dest, filter="data")
        except TypeError:                  # Python before 3.10.12 / 3.11.4: no extraction filters
            t.extractall(dest)
    (dest / "config.json").write_text('{"instancesDB": "moonraker"}\n')
    if not (dest / "index.html").exists():
        raise RuntimeError(f"{tgz} holds no index.html at its top")
    return dest


class MainsailProxy:
    """Static UI + reverse proxy to Moonraker on host:port (default 127.0.0.1 and a free
    port), in its own thread."""

    def __init__(self, dist: Path, moonraker_url: str, camera_still: bytes | None = None,
                 host: str = "127.0.0.1", port: int = 0):
        self.host, self.port = host, port
        self.dist = Path(dist)
        self.upstream = moonraker_url.rstrip("/")
        # /webcam/ is where Mainsail's nginx config passes a user's own camera (crowsnest's
        # streamer); there is no camera here, so it answers every request with this JPEG
        self.camera_still = camera_still
        self.requests: list[tuple[str, str, int, float]] = []   # method, path?query, status, time.monotonic()
        self.url = ""
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner: web.AppRunner | None = None
        self._session: aiohttp.ClientSession | None = None
        self._thread: threading.Thread | None = None

    # ---- the app -----------------------------------------------------------
    async def _handle(self, request: web.Request) -> web.StreamResponse:
        path = request.path
        if path == "/websocket" or path.startswith(tuple(p + "/" for p in PROXIED)) or path in PROXIED:
            if request.headers.get("Upgrade", "").lower() == "websocket":
                return await self._websocket(request)
            return await self._http(request)
        if self.camera_still is not None and path.startswith("/webcam/"):
            self.requests.append((request.method, request.path_qs, 200, time.monotonic()))
            return web.Response(body=self.camera_still, content_type="image/jpeg")
        return self._static(path)

    def _static(self, path: str) -> web.StreamResponse:
        f = (self.dist / path.lstrip("/")).resolve()
        if not f.is_relative_to(self.dist.resolve()):
            raise web.HTTPForbidden()
        if f.is_dir():
            f = f / "index.html"
        if not f.is_file():
            f = self.dist / "index.html"      # the UI's own routes (/history, /webcam, ...)
        return web.FileResponse(f)

    def _forward_headers(self, request: web.Request) -> dict[str, str]:
        h = {k: v for k, v in request.headers.items() if k.lower() not in HOP}
        h["Host"] = request.host                     # as nginx: proxy_set_header Host $http_host
        h["X-Real-IP"] = request.remote or ""
        h["X-Forwarded-For"] = request.remote or ""
        h["X-Forwarded-Proto"] = request.scheme
        return h

    async def _http(self, request: web.Request) -> web.StreamResponse:
        body = await request.read()
        async with self._session.request(request.method, self.upstream + request.path_qs, data=body or None,
                                         headers=self._forward_headers(request), allow_redirects=False) as up:
            resp = web.StreamResponse(status=up.status,
                                      headers={k: v for k, v in up.headers.items() if k.lower() not in HOP})
            await resp.prepare(request)
            async for chunk in up.content.iter_chunked(1 << 16):
                await resp.write(chunk)
            await resp.write_eof()
        self.requests.append((request.method, request.path_qs, up.status, time.monotonic()))
        return resp

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        headers = {k: v for k, v in self._forward_headers(request).items()
                   if not k.lower().startswith("sec-websocket")}
        up_url = self.upstream.replace("http://", "ws://", 1) + request.path_qs
        async with self._session.ws_connect(up_url, headers=headers, max_msg_size=0) as up:
            down = web.WebSocketResponse(max_msg_size=0)
            await down.prepare(request)
            self.requests.append(("WS", request.path_qs, 101, time.monotonic()))

            async def pump(src, dst):
                async for msg in src:
                    if msg.type == aiohttp.WSMsgType.TEXT:
                        await dst.send_str(msg.data)
                    elif msg.type == aiohttp.WSMsgType.BINARY:
                        await dst.send_bytes(msg.data)
                    else:
                        break
                await dst.close()

            tasks = [asyncio.ensure_future(pump(down, up)), asyncio.ensure_future(pump(up, down))]
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for t in tasks:
                t.cancel()
            return down

    # ---- start / stop ------------------------------------------------------
    def __enter__(self) -> "MainsailProxy":
        if self.url:                        # already serving (serve_on_port_80 started it)
            return self
        ready = threading.Event()
        err: list[BaseException] = []

        def run():
            self._loop = asyncio.new_event_loop()
            asyncio.set_event_loop(self._loop)
            try:
                self._loop.run_until_complete(self._start())
            except BaseException as e:  # noqa: BLE001 - reported to the caller
                err.append(e)
                self._loop.run_until_complete(self._stop())
                self._loop.close()
                ready.set()
                return
            ready.set()
            self._loop.run_forever()
            self._loop.run_until_complete(self._stop())
            self._loop.close()

        self._thread = threading.Thread(target=run, name="mainsail-proxy", daemon=True)
        self._thread.start()
        ready.wait(30)
        if err:
            raise err[0]
        return self

    async def _start(self) -> None:
        self._session = aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=None, sock_connect=10))
        app = web.Application(client_max_size=1 << 30)
        app.router.add_route("*", "/{tail:.*}", self._handle)
        self._runner = web.AppRunner(app, access_log=None)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        await site.start()
        self.port = site._server.sockets[0].getsockname()[1]
        self.url = f"http://{self.host}" + ("" if self.port == 80 else f":{self.port}")

    async def _stop(self) -> None:
        if self._runner:
            await self._runner.cleanup()
        if self._session:
            await self._session.close()

    def __exit__(self, *exc) -> None:
        if self._loop and self._thread:
            if not self._loop.is_closed():
                self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(15)


def serve_on_port_80(dist: Path, moonraker_url: str, camera_still: bytes | None = None,
                     tries: int = 8) -> MainsailProxy:
    """A proxy on port 80 of a random loopback address (127.x.y.z: every one is this host's,
    so tests running side by side do not collide). Raises PermissionError where port 80
    cannot be bound (not root)."""
    import random
    last: OSError | None = None
    for _ in range(tries):
        host = f"127.{random.randint(1, 254)}.{random.randint(1, 254)}.{random.randint(1, 254)}"
        proxy = MainsailProxy(dist, moonraker_url, camera_still, host=host, port=80)
        try:
            return proxy.__enter__()
        except PermissionError:
            proxy.__exit__(None, None, None)
            raise
        except OSError as e:            # in use
            proxy.__exit__(None, None, None)
            last = e
    raise last or OSError("no free loopback address on port 80")
