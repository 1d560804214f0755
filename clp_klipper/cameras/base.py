"""What every camera source shares: settings and the fresh-frame contract."""
from __future__ import annotations

import asyncio
import time

import cv2
import numpy as np

from ..errors import CameraError
from .settings import CameraSettings  # noqa: F401 - re-exported


def check_frame(frame: np.ndarray | None, source: str) -> np.ndarray:
    """A frame the detector can use, or a CameraError saying what is wrong with it."""
    if frame is None:
        raise CameraError(f"{source}: returned no image")
    if not isinstance(frame, np.ndarray) or frame.ndim not in (2, 3) or frame.size == 0:
        raise CameraError(f"{source}: returned something that is not an image")
    if frame.ndim == 2:
        frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    elif frame.shape[2] == 4:
        frame = cv2.cvtColor(frame, cv2.COLOR_BGRA2BGR)
    return frame


def decode_jpeg(data: bytes, source: str) -> np.ndarray:
    if not data:
        raise CameraError(f"{source}: empty answer (0 bytes)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise CameraError(f"{source}: answer of {len(data)} bytes is not a decodable image")
    return img


class FrameSource:
    """Base for sources: `capture(after, timeout)` is the Camera port; `grab()` the blocking read."""

    name = "camera"

    async def capture(self, after: float, timeout: float | None = None) -> np.ndarray:
        timeout = self.settings.timeout_s if timeout is None else timeout
        delay = after - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        try:
            frame = await asyncio.wait_for(asyncio.to_thread(self.grab_fresh, after), timeout)
        except asyncio.TimeoutError:
            raise CameraError(f"{self.name}: no frame within {timeout:.1f} s") from None
        return check_frame(frame, self.name)

    def grab_fresh(self, after: float) -> np.ndarray | None:  # pragma: no cover - abstract
        raise NotImplementedError

    async def close(self) -> None:
        pass
