"""A webcam configured in Moonraker, picked by the name Mainsail/Fluidd shows."""
from __future__ import annotations

from urllib.parse import urljoin

import aiohttp
import numpy as np

from ..errors import CameraError
from .base import CameraSettings
from .http import SnapshotCamera


async def lookup_snapshot_url(name: str, moonraker_url: str, session: aiohttp.ClientSession,
                              timeout: float = 5.0) -> str:
    """Moonraker's `GET /server/webcams/list` -> the named webcam's snapshot URL (made absolute)."""
    base = moonraker_url.rstrip("/") + "/"
    try:
        async with session.get(urljoin(base, "server/webcams/list"), timeout=aiohttp.ClientTimeout(total=timeout)) as resp:
            if resp.status != 200:
                raise CameraError(f"Moonraker at {moonraker_url} answered HTTP {resp.status} for the webcam list")
            body = await resp.json()
    except (aiohttp.ClientError, TimeoutError) as exc:
        raise CameraError(f"cannot reach Moonraker at {moonraker_url} to look up webcam {name!r}: {exc}") from None
    cams = body.get("result", {}).get("webcams", [])
    names = [c.get("name", "") for c in cams]
    for cam in cams:
        if cam.get("name", "").lower() == name.lower():
            url = cam.get("snapshot_url") or ""
            if not url:
                raise CameraError(f"webcam {name!r} has no snapshot URL in Moonraker: set one in Mainsail/Fluidd's webcam settings")
            # Mainsail stores URLs relative to the host (e.g. /webcam/?action=snapshot).
            return urljoin(base, url)
    raise CameraError(f"Moonraker has no webcam named {name!r} (it has: {', '.join(names) or 'none'})")


class MoonrakerWebcam(SnapshotCamera):
    def __init__(self, name: str, moonraker_url: str, settings: CameraSettings | None = None):
        super().__init__("", settings)
        self.webcam = name
        self.moonraker_url = moonraker_url
        self.name = f"webcam:{name}"

    async def capture(self, after: float, timeout: float | None = None) -> np.ndarray:
        if not self.url:  # looked up on first use, so a webcam renamed in the UI is found after a restart
            self.url = await lookup_snapshot_url(self.webcam, self.moonraker_url, await self._client())
        return await super().capture(after, timeout)
