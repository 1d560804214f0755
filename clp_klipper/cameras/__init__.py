"""Camera sources behind the controller's Camera port.

A source is named by one string, the same in `[clp_klipper] camera:` and
`clp print --camera`:

    v4l2:/dev/video0            a UVC camera through OpenCV (MJPG, locked exposure/focus/white balance)
    http://HOST/...snapshot     a snapshot URL (crowsnest / ustreamer / mjpg-streamer `?action=snapshot`)
    webcam:NAME                 a webcam configured in Moonraker, by the name Mainsail/Fluidd shows
    files:GLOB                  recorded frames, one per capture in sorted order (replay, tests)
    sim                         the layer renderer (simulator, demos)
    none                        no camera: inspection off

Every source returns a *fresh* frame, exposed after the time the caller gives,
never one sitting in a buffer from before the capture move.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from ..errors import CameraError
from .settings import CameraSettings

if TYPE_CHECKING:  # pragma: no cover
    from .base import FrameSource

__all__ = ["CameraSettings", "FrameSource", "SourceSpec", "parse_source", "open_camera"]



def __getattr__(name: str):
    # FrameSource needs OpenCV: imported when asked for, so parse_source stays light
    if name == "FrameSource":
        from .base import FrameSource
        return FrameSource
    raise AttributeError(name)


KINDS = ("v4l2", "http", "webcam", "files", "sim", "none")


@dataclass(frozen=True)
class SourceSpec:
    kind: str
    target: str = ""
    options: dict = field(default_factory=dict)


def parse_source(spec: str) -> SourceSpec:
    """Parse a camera source string; a clear error for one we do not know."""
    s = (spec or "").strip()
    if not s:
        raise CameraError("no camera source given: use v4l2:/dev/videoN, http://.../snapshot, webcam:NAME, files:GLOB, sim or none")
    low = s.lower()
    if low in ("none", "off"):
        return SourceSpec("none")
    if low == "sim":
        return SourceSpec("sim")
    if low.startswith(("http://", "https://")):
        return SourceSpec("http", s)
    kind, sep, rest = s.partition(":")
    kind = kind.lower()
    if sep and kind in ("v4l2", "webcam", "files") and rest:
        return SourceSpec(kind, rest)
    if s.startswith("/dev/video") or s.startswith("/dev/v4l/"):
        return SourceSpec("v4l2", s)
    raise CameraError(
        f"unknown camera source {spec!r}: use v4l2:/dev/videoN, http://HOST/webcam/?action=snapshot, "
        "webcam:NAME, files:GLOB, sim or none")


def open_camera(spec: str | SourceSpec, settings: CameraSettings | None = None, *,
                moonraker_url: str | None = None, sim_camera=None) -> "FrameSource | None":
    """Build the Camera port for a source. `sim` needs the caller's simulated camera
    (it renders the layer being printed, so it belongs to the host that knows the print)."""
    src = parse_source(spec) if isinstance(spec, str) else spec
    settings = settings or CameraSettings()
    if src.kind == "none":
        return None
    if src.kind == "v4l2":
        from .v4l2 import V4L2Camera
        return V4L2Camera(src.target, settings)
    if src.kind == "http":
        from .http import SnapshotCamera
        return SnapshotCamera(src.target, settings)
    if src.kind == "webcam":
        from .webcam import MoonrakerWebcam
        if not moonraker_url:
            raise CameraError(f"webcam:{src.target} needs Moonraker's address to look the camera up (e.g. http://127.0.0.1:7125)")
        return MoonrakerWebcam(src.target, moonraker_url, settings)
    if src.kind == "files":
        from .files import FilesCamera
        return FilesCamera(src.target, settings)
    if src.kind == "sim":
        if sim_camera is None:
            raise CameraError("camera `sim` is only available where a print is simulated (camera: sim in [clp_klipper], clp simulate, clp demo)")
        return sim_camera
    raise CameraError(f"camera kind {src.kind!r} is not supported")
