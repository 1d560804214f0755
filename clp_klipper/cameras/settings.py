"""A camera's capture settings (a module of its own: no numpy or OpenCV, so the
Moonraker component's process can read them from its options)."""
from __future__ import annotations

from dataclasses import dataclass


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
