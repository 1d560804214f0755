"""Recorded frames from files: one per capture, in sorted order (replay and tests)."""
from __future__ import annotations

import glob
import os

import cv2

from ..errors import CameraError
from .base import CameraSettings, FrameSource


class FilesCamera(FrameSource):
    def __init__(self, pattern: str, settings: CameraSettings | None = None):
        self.settings = settings or CameraSettings()
        self.pattern = os.path.expanduser(pattern)
        self.paths = sorted(glob.glob(self.pattern))
        self.name = f"files:{pattern}"
        if not self.paths:
            raise CameraError(f"files:{pattern} matches no file: check the path and the glob (quote it in a shell)")
        self.next = 0

    def grab_fresh(self, after: float):
        if self.next >= len(self.paths):
            raise CameraError(f"{self.name}: all {len(self.paths)} frames used; the print has more layers than recorded frames")
        path = self.paths[self.next]
        self.next += 1
        img = cv2.imread(path, cv2.IMREAD_COLOR)
        if img is None:
            raise CameraError(f"{self.name}: {path} is not a readable image")
        return img
