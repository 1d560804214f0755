"""A snapshot URL over HTTP (crowsnest / ustreamer / mjpg-streamer), through aiohttp."""
from __future__ import annotations

import asyncio
import time

import aiohttp
import numpy as np

from ..errors import CameraError
from .base import CameraSettings, FrameSource, check_frame, decode_jpeg

MAX_SNAPSHOT_BYTES = 64 * 1024 * 1024


def stream_hint(url: str) -> str:
    if "action=stream" in url:
        return f"use {url.replace('action=stream', 'action=snapshot')} instead"
    if url.rstrip("/").endswith("/stream"):
        return f"use {url.rstrip('/')[:-len('/stream')]}/snapshot instead"
    return "use the camera's snapshot URL (crowsnest: /webcam/?action=snapshot, ustreamer: /snapshot)"


class SnapshotCamera(FrameSource):
    def __init__(self, url: str, settings: CameraSettings | None = None, session: aiohttp.ClientSession | None = None):
        self.url = url
        self.settings = settings or CameraSettings()
        self.name = url
        self._session = session
        self._own_session = session is None

    async def _client(self) -> aiohttp.ClientSession:
        if self._session is None or self._session.closed:
            self._session = aiohttp.ClientSession()
            self._own_session = True
        return self._session

    async def _fetch(self, timeout: float) -> tuple[bytes, float | None]:
        session = await self._client()
        to = aiohttp.ClientTimeout(total=timeout)
        try:
            async with session.get(self.url, timeout=to, headers={"Cache-Control": "no-cache"}) as resp:
                ctype = resp.headers.get("Content-Type", "").lower()
                if ctype.startswith("multipart/"):
                    raise CameraError(f"{self.url} is a video stream ({ctype.split(';')[0]}), not a snapshot: {stream_hint(self.url)}")
                if resp.status != 200:
                    raise CameraError(f"{self.url} answered HTTP {resp.status}: check the URL in the camera setting")
                # read(n) returns what has arrived so far (at most n): read to the end, up to the limit
                chunks, size = [], 0
                while size <= MAX_SNAPSHOT_BYTES:
                    chunk = await resp.content.read(MAX_SNAPSHOT_BYTES + 1 - size)
                    if not chunk:
                        break
                    chunks.append(chunk)
                    size += len(chunk)
                data = b"".join(chunks)
                if len(data) > MAX_SNAPSHOT_BYTES:
                    raise CameraError(f"{self.url} sent more than {MAX_SNAPSHOT_BYTES >> 20} MB: it is probably a stream; {stream_hint(self.url)}")
                stamp = resp.headers.get("X-Timestamp")  # ustreamer: wall-clock time the frame was grabbed
                return data, float(stamp) if stamp else None
        except asyncio.TimeoutError:
            raise CameraError(f"{self.url}: no snapshot within {timeout:.1f} s (a stream URL never ends: {stream_hint(self.url)})") from None
        except aiohttp.ClientError as exc:
            raise CameraError(f"{self.url}: {exc.__class__.__name__}: {exc}") from None

    async def capture(self, after: float, timeout: float | None = None) -> np.ndarray:
        timeout = self.settings.timeout_s if timeout is None else timeout
        deadline = time.monotonic() + timeout
        delay = after - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        after_wall = time.time() - (time.monotonic() - after)
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise CameraError(f"{self.url}: no fresh snapshot within {timeout:.1f} s")
            data, stamp = await self._fetch(left)
            if len(data) < self.settings.min_bytes:
                raise CameraError(f"{self.url}: snapshot of {len(data)} bytes is empty or truncated")
            # A snapshot server hands out its newest frame; when it says when that frame was
            # grabbed, refuse one from before the capture move settled.
            if stamp is not None and stamp < after_wall:
                await asyncio.sleep(0.02)
                continue
            return check_frame(decode_jpeg(data, self.url), self.url)

    async def close(self) -> None:
        if self._own_session and self._session is not None:
            await self._session.close()
