"""The controller's policy: every knob of the per-layer loop in one place.

    Policy()                                   the defaults (the paper's: threshold 3, flow 0.2, speed 0.6)
    Policy.from_dict({"threshold": 4, ...})    checked against the limits below -> ClpError on a bad value
    Policy.from_profile("filaflex60a", {...})  a named per-filament profile (profiles.yaml) plus overrides
    policy.to_dict()                           what the report's "settings" holds

`detect` is a mapping of detection settings (the vision core's DetectSettings
fields: threshold mode and values, defect size limits); `detect_settings()` turns
it into a DetectSettings. docs/control.md lists every option with its default
and limits.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ..errors import ClpError

ESCALATIONS = ("continue", "notify", "pause")
CORRECTIONS = ("auto", "whole", "local")
FRAMES = ("all", "flagged", "none")

PROFILES_FILE = Path(__file__).resolve().parent.parent / "data" / "profiles.yaml"

# name: (type, min, max) for numbers; (type, choices) for strings; (bool,) for flags.
_LIMITS: dict[str, tuple] = {
    "enabled": (bool,),
    "shadow": (bool,),
    "coverage": (bool,),
    "threshold": (int, 1, 10000),
    "flow": (float, 0.01, 1.0),
    "speed": (float, 0.05, 1.0),
    "max_passes": (int, 1, 5),
    "escalation": (str, ESCALATIONS),
    "correction": (str, CORRECTIONS),
    "local_margin_mm": (float, 0.5, 50.0),
    "local_merge_mm": (float, 0.0, 20.0),
    "local_max_share": (float, 0.05, 1.0),
    "local_hop_mm": (float, 0.1, 5.0),
    "skip_reinspect_small": (bool,),
    "small_hole_mm2": (float, 0.01, 10.0),
    "settle_s": (float, 0.0, 10.0),
    "lift_mm": (float, 0.2, 20.0),
    "move_timeout_s": (float, 0.5, 600.0),
    "capture_timeout_s": (float, 0.05, 60.0),
    "detect_timeout_s": (float, 0.1, 120.0),
    "correct_timeout_s": (float, 1.0, 7200.0),
    "travel_speed_mm_s": (float, 5.0, 1000.0),
    "frames": (str, FRAMES),
    "jpeg_quality": (int, 30, 100),
    "start_layer": (int, 1, 100000),
}


def limits(key: str) -> tuple:
    """(type, min, max) or (type, choices) or (bool,) of a policy option: the one table the
    other readers (the [clp_klipper] section) take their bounds from."""
    return _LIMITS[key]


@dataclass
class Policy:
    enabled: bool = True             # False: layers are passed through, nothing inspected or corrected
    threshold: int = 3               # defect count >= threshold -> correct the layer
    detect: dict = field(default_factory=dict)  # detection settings (DetectSettings fields), overrides only
    flow: float = 0.2                # ironing extrusion factor (the paper: 20 %)
    speed: float = 0.6               # ironing speed factor (the paper: 60 %)
    max_passes: int = 2              # correction passes per layer (each one re-inspected)
    escalation: str = "notify"       # defects remain after max_passes: continue | notify | pause
    shadow: bool = False             # inspect and record, never correct (tuning on real prints)
    correction: str = "auto"         # auto (local where it seals as well, else whole) | whole (the paper's) | local
    local_margin_mm: float = 1.0     # local ironing: how far each patch reaches past its defect's edge
    local_merge_mm: float = 1.0      # local: patches whose discs come this close are ironed as one
    local_max_share: float = 0.4     # auto: local only when its pass costs at most this share of the whole layer's
    local_hop_mm: float = 0.4        # local: the lift of a travel that crosses a wall (whole-layer passes lift 1 mm)
    skip_reinspect_small: bool = True  # local: no re-inspection when every patch is one small hole the seal rule closes
    small_hole_mm2: float = 0.8      # the seal rule's largest hole (mm^2)
    settle_s: float = 0.2            # wait at the capture pose before the exposure (vibration)
    lift_mm: float = 1.0             # nozzle above the layer at capture (the camera's focus distance)
    move_timeout_s: float = 30.0
    capture_timeout_s: float = 5.0
    detect_timeout_s: float = 10.0
    correct_timeout_s: float = 600.0  # at least; a long layer gets 3x its estimated time
    travel_speed_mm_s: float = 150.0  # the controller's own moves (to and from the capture pose)
    frames: str = "all"              # JPEG crops kept: all | flagged (only layers over threshold) | none
    jpeg_quality: int = 80
    start_layer: int = 1             # layers below are passed through (first layer: bed adhesion)
    coverage: bool = True            # judge only where the layer's own lines were laid (sparse infill is no defect)
    profile: str | None = None       # the profile this came from (informational)

    # ---- construction -------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict[str, Any] | None, base: "Policy | None" = None, check_detect: bool = True) -> "Policy":
        """`base` (default: the defaults) updated with `d`; every value checked (the detection
        settings only with `check_detect`: that imports the vision core)."""
        pol = dataclasses.replace(base) if base else cls()
        pol.detect = dict(pol.detect)
        for key, value in (d or {}).items():
            key = str(key).replace("-", "_")
            if key == "detect":
                if not isinstance(value, dict):
                    raise ClpError(f"policy: detect must be a mapping of detection settings, got {value!r}")
                pol.detect.update(value)
                continue
            if key == "profile":
                pol.profile = None if value is None else str(value)
                continue
            if key not in _LIMITS:
                raise ClpError(f"policy: unknown option {key!r} (known: {', '.join(sorted(_LIMITS))}, detect, profile)")
            setattr(pol, key, _check(key, value))
        if check_detect:
            pol.validate_detect()
        return pol

    @classmethod
    def from_profile(cls, name: str, overrides: dict[str, Any] | None = None, path: str | os.PathLike | None = None,
                     check_detect: bool = True) -> "Policy":
        profiles = load_profiles(path)
        if name not in profiles:
            raise ClpError(f"policy: no profile {name!r} (known: {', '.join(sorted(profiles))})")
        pol = cls.from_dict(profiles[name], check_detect=check_detect)
        pol.profile = name
        return cls.from_dict(overrides or {}, base=pol, check_detect=check_detect)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["detect"] = dict(self.detect)
        return d

    # ---- detection settings --------------------------------------------
    def detect_settings(self):
        """The vision core's DetectSettings with this policy's overrides."""
        DetectSettings = _detect_settings_class()
        if DetectSettings is None:
            return dict(self.detect)
        return DetectSettings(**self.detect)

    def validate_detect(self) -> None:
        """Unknown detection keys are an error now, not at the first layer."""
        DetectSettings = _detect_settings_class()
        if DetectSettings is None or not self.detect:
            return
        if dataclasses.is_dataclass(DetectSettings):
            known = {f.name for f in dataclasses.fields(DetectSettings)}
            bad = sorted(set(self.detect) - known)
            if bad:
                raise ClpError(f"policy: unknown detect option(s) {', '.join(bad)} (known: {', '.join(sorted(known))})")
        try:
            self.detect_settings()
        except ClpError:
            raise
        except (TypeError, ValueError) as exc:
            raise ClpError(f"policy: bad detect settings: {exc}") from None


def _check(key: str, value: Any) -> Any:
    spec = _LIMITS[key]
    kind = spec[0]
    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "yes", "no", "on", "off", "1", "0"):
            return value.lower() in ("true", "yes", "on", "1")
        raise ClpError(f"policy: {key} must be true or false, got {value!r}")
    if kind is str:
        if not isinstance(value, str) or value not in spec[1]:
            raise ClpError(f"policy: {key} must be one of {', '.join(spec[1])}, got {value!r}")
        return value
    lo, hi = spec[1], spec[2]
    try:
        if isinstance(value, bool):
            raise ValueError
        num = kind(value)
        if kind is int and float(value) != num:
            raise ValueError
    except (TypeError, ValueError):
        raise ClpError(f"policy: {key} must be a{'n integer' if kind is int else ' number'}, got {value!r}") from None
    if num != num or not lo <= num <= hi:
        raise ClpError(f"policy: {key} must be between {lo} and {hi}, got {value!r}")
    return num


def _detect_settings_class():
    try:
        from ..vision.detect import DetectSettings
    except ImportError:
        return None
    return DetectSettings


def load_profiles(path: str | os.PathLike | None = None) -> dict[str, dict]:
    """Named profiles: the bundled file, or `path`."""
    path = Path(os.path.expanduser(os.fspath(path))) if path else PROFILES_FILE
    try:
        with open(path, "r", encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except FileNotFoundError:
        raise ClpError(f"profiles file {path} not found") from None
    except yaml.YAMLError as exc:
        raise ClpError(f"{path}: not valid YAML: {exc}") from None
    profiles = (data or {}).get("profiles", data) if isinstance(data, dict) else None
    if not isinstance(profiles, dict) or not all(isinstance(v, dict) for v in profiles.values()):
        raise ClpError(f"{path}: expected `profiles:` with one mapping of options per profile name")
    return profiles
