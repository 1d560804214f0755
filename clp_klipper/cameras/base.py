"""What every camera source shares: settings and the fresh-frame contract."""
from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import CameraError


@dataclass
class CameraSettings:
    width: int | None = None           # requested resolution (V4L2); None keeps the device's
    height: int | None = None
    fourcc: str = "MJPG"               # V4L2 pixel format; MJPG gives 4K at usable frame rates over USB 2
    exposure: float | None = None      # V4L2 exposure (device units, e.g. 100 us steps); None = auto (not advised)
    focus: float | None = None         # V4L2 absolute focus; None = leave the device's
    white_balance: float | None = None # V4L2 white balance temperature (K); None = leave
    gain: float | None = None
    flush_frames: int = 4              # frames read and dropped before a capture (driver queues hold old ones)
    timeout_s: float = 5.0             # per capture
    min_bytes: int = 1024              # a smaller snapshot is an empty or truncated answer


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
