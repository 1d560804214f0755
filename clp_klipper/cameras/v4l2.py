"""A UVC camera through OpenCV's V4L2 backend.

Exposure, focus and white balance are set to fixed values and set again before
every capture: auto-exposure drifting between layers would move a fixed
threshold. Frames queued in the driver from before the capture move are read
and dropped.
"""
from __future__ import annotations

import glob
import os
import re
import threading

import cv2

from ..errors import CameraError
from .base import CameraSettings, FrameSource

_V4L2_MANUAL_EXPOSURE = 1   # V4L2_EXPOSURE_MANUAL as OpenCV's V4L2 backend takes it
_V4L2_AUTO_EXPOSURE = 3     # V4L2_EXPOSURE_APERTURE_PRIORITY


def list_devices() -> list[str]:
    return sorted(glob.glob("/dev/video*"), key=lambda p: int(re.sub(r"\D", "", p) or 0))


def resolve_device(target: str) -> tuple[str | int, bool]:
    """`/dev/videoN`, a `/dev/v4l/by-id/...` link, or a bare index -> (what to open, is_device).
    A regular file (a recorded video or an image sequence pattern like frame_%03d.png) is
    opened through OpenCV's file backends: how the tests and a dry run use this source."""
    t = target.strip()
    if re.fullmatch(r"\d+", t):
        t = f"/dev/video{t}"
    if t.startswith("/dev/"):
        real = os.path.realpath(t)
        if not os.path.exists(real):
            have = ", ".join(list_devices()) or "none"
            raise CameraError(f"camera device {target} does not exist (video devices here: {have}); "
                              "check the cable and `v4l2-ctl --list-devices`")
        if not re.fullmatch(r"/dev/video\d+", real):
            raise CameraError(f"{target} resolves to {real}, which is not a V4L2 video device")
        if not os.access(real, os.R_OK | os.W_OK):
            raise CameraError(f"no permission to open {real}: add the Moonraker user to the `video` group")
        return real, True
    if "%" in t or os.path.isfile(t):
        return t, False
    raise CameraError(f"v4l2:{target} is neither a video device nor a file")


class V4L2Camera(FrameSource):
    def __init__(self, target: str, settings: CameraSettings | None = None):
        self.settings = settings or CameraSettings()
        self.source, self.is_device = resolve_device(target)
        self.name = f"v4l2:{target}"
        self._cap: cv2.VideoCapture | None = None
        self._lock = threading.Lock()

    def _open(self) -> cv2.VideoCapture:
        if self._cap is not None and self._cap.isOpened():
            return self._cap
        backend = cv2.CAP_V4L2 if self.is_device else cv2.CAP_ANY
        cap = cv2.VideoCapture(self.source, backend)
        if not cap.isOpened():
            raise CameraError(f"{self.name}: OpenCV could not open {self.source} (is another program, e.g. a streamer, using it?)")
        s = self.settings
        if self.is_device:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*s.fourcc))
            if s.width and s.height:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, s.width)
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, s.height)
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        self._cap = cap
        return cap

    def apply_controls(self, cap: cv2.VideoCapture) -> list[str]:
        """Lock exposure, focus and white balance; returns the controls the device refused."""
        s = self.settings
        refused = []
        wanted = []
        if s.exposure is not None:
            wanted += [(cv2.CAP_PROP_AUTO_EXPOSURE, _V4L2_MANUAL_EXPOSURE, "auto exposure off"),
                       (cv2.CAP_PROP_EXPOSURE, s.exposure, "exposure")]
        if s.focus is not None:
            wanted += [(cv2.CAP_PROP_AUTOFOCUS, 0, "autofocus off"), (cv2.CAP_PROP_FOCUS, s.focus, "focus")]
        if s.white_balance is not None:
            wanted += [(cv2.CAP_PROP_AUTO_WB, 0, "auto white balance off"),
                       (cv2.CAP_PROP_WB_TEMPERATURE, s.white_balance, "white balance")]
        if s.gain is not None:
            wanted.append((cv2.CAP_PROP_GAIN, s.gain, "gain"))
        for prop, value, label in wanted:
            if self.is_device and not cap.set(prop, value):
                refused.append(label)
        return refused

    def grab_fresh(self, after: float):
        with self._lock:
            cap = self._open()
            self.apply_controls(cap)
            # Drop what the driver queued before the capture pose was reached.
            for _ in range(self.settings.flush_frames if self.is_device else 0):
                cap.grab()
            ok, frame = cap.read()
            if not ok or frame is None:
                if not self.is_device:
                    raise CameraError(f"{self.name}: the recording has no more frames")
                raise CameraError(f"{self.name}: the device returned no frame (unplugged, or bandwidth too low for this resolution: try MJPG or a lower resolution)")
            return frame

    async def close(self) -> None:
        with self._lock:
            if self._cap is not None:
                self._cap.release()
                self._cap = None
