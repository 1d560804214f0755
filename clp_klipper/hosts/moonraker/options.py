"""The `[clp_klipper]` options: each read once, with its default and limits.

`read_options(config)` takes Moonraker's ConfigHelper (or anything with the same
get/getint/getfloat/getboolean signatures) and returns an `Options`; a bad value
raises Moonraker's config error with the option's name, at Moonraker's start.
docs/klipper.md lists them.
"""
from __future__ import annotations

import os
import re
from dataclasses import asdict, dataclass, field
from typing import Any

from ...cameras.settings import CameraSettings
from ...control.policy import Policy, limits
from ...errors import ClpError

SIM_PRESETS = ("good", "medium", "poor")
DEFAULT_WORKER_MEMORY_MB = 1024


@dataclass
class Options:
    camera: str = "webcam:head"
    calibration: str = "~/printer_data/config/clp_camera.yaml"
    prepare_on_upload: bool = True
    sim_preset: str = "medium"
    sim_seed: int = 1
    sim_latency: float | None = None    # camera: sim only; default the simulator's own capture time
    profile: str | None = None
    threshold: int | None = None
    max_passes: int | None = None
    escalation: str | None = None
    correction: str | None = None       # auto | whole | local (the policy's default: auto)
    shadow: bool = False
    start_layer: int | None = None
    report_path: str = ""               # default: <data_path>/clp/reports
    report_retention: int = 20
    frames: str | None = None
    camera_settings: CameraSettings = field(default_factory=CameraSettings)
    chamber_camera: str = ""            # optional overview camera: one frame per layer into the report
    light_on_gcode: str = ""
    light_off_gcode: str = ""
    light_settle: float = 0.0
    mqtt_publish: bool = True           # publish results when Moonraker has an [mqtt] section
    mqtt_topic: str = "{instance}/clp"  # {instance}: [mqtt] instance_name
    mqtt_discovery: bool = False        # Home Assistant discovery configs
    policy_extra: dict = field(default_factory=dict)
    webcam: bool = True                 # the last inspected layer as a Moonraker webcam
    webcam_name: str = "clp"
    webcam_fps: int = 1
    webcam_require_auth: bool = False   # camera streams are served without authorisation
    webcam_file: str = ""               # <data_path>/clp/webcam/<webcam_name>.jpg (not an option)
    worker_memory_mb: int = DEFAULT_WORKER_MEMORY_MB   # the image worker's memory limit (RSS)
    worker_layer_timeout: float = 60.0  # the most one layer may take of the worker's own time

    def policy(self, check_detect: bool = True) -> Policy:
        over: dict[str, Any] = dict(self.policy_extra)
        for key in ("threshold", "max_passes", "escalation", "correction", "start_layer", "frames"):
            v = getattr(self, key)
            if v is not None:
                over[key] = v
        if self.shadow:
            over["shadow"] = True
        if self.profile:
            return Policy.from_profile(self.profile, over, check_detect=check_detect)
        return Policy.from_dict(over, check_detect=check_detect)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (for the image worker, which rebuilds them with `from_dict`)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Options":
        d = dict(d)
        d["camera_settings"] = CameraSettings(**d.get("camera_settings", {}))
        return cls(**d)


# Policy options a Klipper user may set in [clp_klipper] besides the named ones (docs/klipper.md).
LOCAL_KEYS = ("local_margin_mm", "local_hop_mm")


def read_options(config, data_path: str | None = None) -> Options:
    """Every option read once. Raises config.error (Moonraker) on a bad value."""
    o = Options()
    o.camera = config.get("camera", o.camera).strip()
    o.calibration = config.get("calibration", o.calibration).strip()
    o.prepare_on_upload = config.getboolean("prepare_on_upload", o.prepare_on_upload)
    o.sim_preset = config.get("sim_preset", o.sim_preset).strip().lower()
    o.sim_seed = config.getint("sim_seed", o.sim_seed, minval=0)
    o.sim_latency = config.getfloat("sim_latency", None, minval=0.0, maxval=30.0)
    prof = config.get("profile", None)
    o.profile = prof.strip() if prof else None
    o.threshold = config.getint("threshold", None, minval=1, maxval=10000)
    o.max_passes = config.getint("max_passes", None, minval=1, maxval=5)
    esc = config.get("escalation", None)
    o.escalation = esc.strip().lower() if esc else None
    corr = config.get("correction", None)
    o.correction = corr.strip().lower() if corr else None
    o.shadow = config.getboolean("shadow", o.shadow)
    for key in LOCAL_KEYS:   # local ironing's reach and hop, bounded as the policy bounds them
        _, lo, hi = limits(key)
        v = config.getfloat(key, None, minval=lo, maxval=hi)
        if v is not None:
            o.policy_extra[key] = v
    o.start_layer = config.getint("start_layer", None, minval=1)
    default_reports = os.path.join(data_path, "clp", "reports") if data_path else "~/printer_data/clp/reports"
    o.report_path = os.path.expanduser(config.get("report_path", default_reports).strip())
    o.report_retention = config.getint("report_retention", o.report_retention, minval=1, maxval=10000)
    frames = config.get("frames", None)
    o.frames = frames.strip().lower() if frames else None
    o.camera_settings = read_camera_settings(config)
    o.chamber_camera = config.get("chamber_camera", "").strip()
    o.light_on_gcode = config.get("light_on_gcode", "").strip()
    o.light_off_gcode = config.get("light_off_gcode", "").strip()
    o.light_settle = config.getfloat("light_settle", 0.0, minval=0.0, maxval=10.0)
    o.mqtt_publish = config.getboolean("mqtt_publish", o.mqtt_publish)
    o.mqtt_topic = config.get("mqtt_topic", o.mqtt_topic).strip()
    o.mqtt_discovery = config.getboolean("mqtt_discovery", o.mqtt_discovery)
    o.webcam = config.getboolean("webcam", o.webcam)
    o.webcam_name = config.get("webcam_name", o.webcam_name).strip()
    if not re.fullmatch(r"[A-Za-z0-9_.-]{1,40}", o.webcam_name):
        raise config.error(f"[clp_klipper] webcam_name must be 1-40 letters, digits, _ . or -, got {o.webcam_name!r}")
    o.webcam_fps = config.getint("webcam_fps", o.webcam_fps, minval=1, maxval=5)
    o.webcam_require_auth = config.getboolean("webcam_require_auth", o.webcam_require_auth)
    webcam_dir = os.path.join(data_path, "clp", "webcam") if data_path else os.path.expanduser("~/printer_data/clp/webcam")
    o.webcam_file = os.path.join(webcam_dir, f"{o.webcam_name}.jpg")
    o.worker_memory_mb = config.getint("worker_memory_mb", o.worker_memory_mb, minval=256, maxval=65536)
    o.worker_layer_timeout = config.getfloat("worker_layer_timeout", o.worker_layer_timeout, minval=5.0, maxval=3600.0)
    if o.sim_preset not in SIM_PRESETS:
        raise config.error(f"[clp_klipper] sim_preset must be one of {', '.join(SIM_PRESETS)}, got {o.sim_preset!r}")
    try:
        from ...cameras import parse_source
        parse_source(o.camera)
        if o.chamber_camera:
            if parse_source(o.chamber_camera).kind == "sim":
                raise ClpError("chamber_camera cannot be sim (the simulator renders only the head camera)")
        # the detection settings are checked by the image worker when it starts (they need
        # the vision core, which this process never imports)
        o.policy(check_detect=False)
    except ClpError as exc:
        raise config.error(f"[clp_klipper] {exc}") from None
    return o


def read_camera_settings(config) -> CameraSettings:
    """The head camera's capture settings (docs/cameras.md), each read once with its limits."""
    c = CameraSettings()
    c.width = config.getint("camera_width", None, minval=16, maxval=16384)
    c.height = config.getint("camera_height", None, minval=16, maxval=16384)
    if (c.width is None) != (c.height is None):
        raise config.error("[clp_klipper] camera_width and camera_height go together")
    c.fourcc = config.get("camera_fourcc", c.fourcc).strip()
    if len(c.fourcc) != 4:
        raise config.error(f"[clp_klipper] camera_fourcc must be 4 characters (e.g. MJPG), got {c.fourcc!r}")
    c.exposure = config.getfloat("camera_exposure", None, minval=0.0)
    c.focus = config.getfloat("camera_focus", None, minval=0.0)
    c.white_balance = config.getfloat("camera_white_balance", None, minval=1000.0, maxval=15000.0)
    c.flush_frames = config.getint("camera_flush_frames", c.flush_frames, minval=0, maxval=30)
    c.timeout_s = config.getfloat("camera_timeout", c.timeout_s, minval=0.5, maxval=60.0)
    return c
