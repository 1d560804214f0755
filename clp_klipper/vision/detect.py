"""Detect holes and gaps in the newest layer (the paper's detection subsystem).

Inside the segmented layer (see segment.py): grayscale, blur, threshold (dark =
under-extruded), 8-connected components, and a size filter in physical units.
Two threshold modes:

* ``fixed`` (the paper): one gray level for every layer. Fails on dark or
  translucent filament and when the light level changes.
* ``auto``: each pixel is compared with the *local* normal look of the layer
  (a masked, defect-excluding local mean of the brightest channel), so colour,
  exposure, light gradients and vignetting divide out; the cut-off is set from
  robust statistics of that ratio (median, IQR) with a contrast floor, so a
  clean layer yields nothing and a real hole stands out.

A frame that cannot be judged (none, wrong size, black, overexposed, blurred,
flat, layer not in view) gives ``count=None`` and ``judged=False`` — never
"no defects".
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import cv2
import numpy as np

from ..gcode.model import Loop
from . import order
from .camera import CameraModel, Pose
from .segment import DEFAULT_MARGIN_MM, Segmentation, mask_holds, segment

MODES = ("fixed", "auto")
REF_PX_PER_MM = 35.8      # the paper's head camera: pixel settings are meant at this scale
NOISE_FLOOR = 32.0        # gray levels: the texture test's level never counts as less than this above 0
JOIN_MAX_RATIO = 2.0      # _join_pieces: a joining region is at most this many times its pieces' area
GLINT_RATIO = 0.2         # a glint: brighter than the glint opening of the look by this fraction of (level + NOISE_FLOOR)
EDGE_MIN_PX = 5.0         # no edge is sharper than the optics allow: edge_mm never asks for less than this


@dataclass
class DetectSettings:
    """Detection settings (docs/vision.md lists each with its default and limits)."""

    mode: str = "auto"                    # fixed | auto
    threshold: float = 90.0               # fixed: gray level 0..255; darker pixels are defect pixels
    blur: int = 5                         # Gaussian kernel before the threshold (px, odd; 0 or 1 = none)
    margin_mm: float = DEFAULT_MARGIN_MM  # mask erosion along the walls (mm)
    nozzle_mm: float = 0.4                # nozzle diameter: the default size limits scale with it
    min_defect_mm: float | None = None    # smallest defect, equivalent diameter (mm); None = 0.5 x nozzle
    max_defect_mm: float | None = None    # largest defect, equivalent diameter (mm); None = 20 x nozzle
    min_area_px: float | None = None      # explicit pixel-area limits; override the mm limits when set
    max_area_px: float | None = None
    auto_contrast: float = 0.30           # auto: a defect pixel is at least this much darker than the normal look
    auto_max_contrast: float = 0.70       # auto: ... and never needs to be darker than this
    auto_tail: float = 0.0002             # auto: fraction of clean layer pixels allowed below the cut-off
    auto_gap: float = 0.06                # auto: cut-off this far (ratio) below the darkest clean texture
    open_mm: float = 0.16                 # auto: dark lines/specks thinner than this (mm) are not defects
    close_mm: float = 0.3                 # auto: closing that joins dark pieces split by bright bridges thinner than this (mm)
    background_mm: float = 2.5            # auto: window of the local normal-look estimate (mm)
    glint_mm: float = 0.36                # auto: bright specks (glints) narrower than this (mm) are replaced by their surroundings
    ring_cov: float = 0.25                # auto: a defect's surroundings on the layer must be smooth: spread / median <= this (0 = off)
    ring_mm: tuple = (0.15, 0.6)          # auto: the ring (mm from the defect's edge) where ring_cov is measured
    texture_mm: float = 1.2               # auto: the neighbourhood out to this (mm from the edge) must not be rough ...
    texture_rough: float = 1.2            # auto: ... its median gradient over its level <= this per mm (0 = off)
    ring_spread: str = "std"              # auto: the ring's spread: std, or iqr (IQR / 1.349, robust to glints)
    ring_vs: str = "median"               # auto: ring_cov is relative to the ring's median, or to the candidate's contrast
    ring_contrast: float = 0.2            # auto: a defect's median is at least this much darker than its ring's (0 = off)
    grow: float = 0.5                     # auto: hysteresis: a defect extends to where it is darker than cut-off + grow x (normal - cut-off)
    grow_mm: float = 0.3                  # auto: ... within this distance of its clearly dark core (0 grow = off)
    split_mm: float = 1.5                 # auto: a rejected dark region is searched again for holes narrower than this (mm; 0 = off)
    edge_mm: float = 0.25                 # auto: a defect's edge is no softer than this (contrast / edge gradient, mm; 0 = off)
    black_level: float = 10.0             # quality: 99th percentile of the layer below this = black frame
    saturated_fraction: float = 0.5       # quality: more of the layer at >= 250 than this = overexposed
    min_sharpness: float = 1.4            # quality: edge-sharpness ratio below this = blurred frame
    min_mask_px: int = 200                # quality: fewer layer pixels in view than this = cannot judge
    register: bool = True                 # align the outline to the photo first (vision/register.py)
    gaps: bool = True                     # auto: also find thin elongated gaps (narrower than open_mm) along the lines
    gap_min_mm: float = 1.0               # auto: a gap is at least this long (mm)
    gap_elongation: float = 4.0           # auto: ... and at least this many times longer than wide
    gap_unit_mm: float = 2.0              # a gap counts ceil(length / this) in the layer's tally (a 5 mm gap counts 3)
    gap_angle_deg: float = 25.0           # with the layer's lines (coverage): a gap runs within this of the nearest line
    join: bool = True                     # auto: accepted pieces inside one darker region (hysteresis, no reach) are one hole
    learned: dict | None = None           # auto: the print's normal look (vision/look.py NormalLook.cutoffs()): {"tail": ratio}

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not 0 <= self.threshold <= 255:
            raise ValueError(f"threshold must be 0..255, got {self.threshold}")
        if self.blur < 0 or self.blur > 51:
            raise ValueError(f"blur must be 0..51 px, got {self.blur}")
        if self.margin_mm < 0 or self.margin_mm > 5:
            raise ValueError(f"margin_mm must be 0..5, got {self.margin_mm}")
        if self.nozzle_mm <= 0:
            raise ValueError("nozzle_mm must be > 0")
        if not 0 < self.auto_contrast < self.auto_max_contrast < 1:
            raise ValueError(f"need 0 < auto_contrast < auto_max_contrast < 1, got {self.auto_contrast}, {self.auto_max_contrast}")
        if not 0 <= self.auto_tail < 0.2 or not 0 <= self.auto_gap < 0.5 or not 0 <= self.open_mm <= 1 \
                or not 0 <= self.close_mm <= 2:
            raise ValueError("auto_tail must be 0..0.2, auto_gap 0..0.5, open_mm 0..1, close_mm 0..2")
        if not 0 <= self.glint_mm <= 1 or not 0 <= self.ring_cov <= 2:
            raise ValueError(f"glint_mm must be 0..1 and ring_cov 0..2, got {self.glint_mm}, {self.ring_cov}")
        if not 0 <= self.split_mm <= 5 or not 0 <= self.texture_mm <= 5 or not 0 <= self.texture_rough <= 20:
            raise ValueError(f"split_mm and texture_mm must be 0..5 mm, texture_rough 0..20 per mm, got "
                             f"{self.split_mm}, {self.texture_mm}, {self.texture_rough}")
        if len(self.ring_mm) != 2 or not 0 <= self.ring_mm[0] < self.ring_mm[1] <= 5:
            raise ValueError(f"ring_mm must be (inner, outer) with 0 <= inner < outer <= 5 mm, got {self.ring_mm}")
        lo, hi = self.defect_mm
        if not 0 < lo < hi:
            raise ValueError(f"min_defect_mm must be > 0 and < max_defect_mm (got {lo}, {hi})")

    @property
    def defect_mm(self) -> tuple[float, float]:
        lo = self.min_defect_mm if self.min_defect_mm is not None else 0.5 * self.nozzle_mm
        hi = self.max_defect_mm if self.max_defect_mm is not None else 20.0 * self.nozzle_mm
        return float(lo), float(hi)

    @property
    def area_mm2(self) -> tuple[float, float]:
        """Area limits from the equivalent diameters: pi/4 d^2."""
        lo, hi = self.defect_mm
        return math.pi / 4 * lo * lo, math.pi / 4 * hi * hi

    def area_px(self, px_per_mm: float) -> tuple[float, float]:
        if self.min_area_px is not None or self.max_area_px is not None:
            return float(self.min_area_px or 0.0), float(self.max_area_px if self.max_area_px is not None else math.inf)
        a, b = self.area_mm2
        s = px_per_mm * px_per_mm
        return a * s, b * s

    @classmethod
    def preset(cls, name: str, **over) -> "DetectSettings":
        """`default` (auto, physical size limits) or `paper`: the paper's fixed threshold with its
        numbers 15 and 300 used as pixel *areas*, as its public code does. The paper meant
        defect widths of ~1-20 nozzle diameters; at 35.8 px/mm those are areas of ~160-
        160 000 px, so `paper` drops every hole wider than ~0.55 mm (see docs/vision.md)."""
        if name == "default":
            return cls(**over)
        if name == "paper":
            base = dict(mode="fixed", min_area_px=15.0, max_area_px=300.0, margin_mm=0.0)
            base.update(over)
            return cls(**base)
        raise ValueError(f"unknown detection preset {name!r} (default, paper)")


@dataclass
class Defect:
    centroid_px: tuple[float, float]       # full-frame pixel
    x_mm: float                            # bed frame, on the layer plane
    y_mm: float
    area_px: int
    area_mm2: float
    bbox_px: tuple[int, int, int, int]     # x, y, w, h (full frame)
    bbox_mm: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax (bed)

    @property
    def size_mm(self) -> float:
        """Equivalent diameter."""
        return math.sqrt(4 * self.area_mm2 / math.pi)

    def to_dict(self) -> dict:
        return {
            "x_mm": round(self.x_mm, 3), "y_mm": round(self.y_mm, 3),
            "area_mm2": round(self.area_mm2, 4), "area_px": int(self.area_px),
            "centroid_px": [round(self.centroid_px[0], 1), round(self.centroid_px[1], 1)],
            "bbox_px": [int(v) for v in self.bbox_px],
            "size_mm": round(self.size_mm, 3),
        }


@dataclass
class Gap:
    """A thin elongated gap along the toolpath (sized by length and width, not by area)."""

    centroid_px: tuple[float, float]
    x_mm: float
    y_mm: float
    length_mm: float
    width_mm: float
    angle_deg: float                      # direction in the bed frame (degrees from +x)
    weight: int                           # what it adds to the layer's tally: ceil(length / gap_unit_mm)
    bbox_px: tuple[int, int, int, int]

    def to_dict(self) -> dict:
        return {"x_mm": round(self.x_mm, 3), "y_mm": round(self.y_mm, 3), "length_mm": round(self.length_mm, 3),
                "width_mm": round(self.width_mm, 3), "angle_deg": round(self.angle_deg, 1), "weight": self.weight,
                "centroid_px": [round(self.centroid_px[0], 1), round(self.centroid_px[1], 1)],
                "bbox_px": [int(v) for v in self.bbox_px]}


@dataclass
class Detection:
    count: int | None                      # None when the frame cannot be judged
    defects: list[Defect]
    threshold: float | None                # gray level used (auto: the ratio x the median local look)
    quality: str                           # "ok" or why the frame cannot be judged
    judged: bool
    brightness: dict                       # mean, median, p1, p99, saturated, sharpness (layer pixels)
    elapsed_ms: float
    mode: str = "auto"
    threshold_ratio: float | None = None   # auto: cut-off as a fraction of the local normal look
    px_per_mm: float = 0.0
    roi: tuple[int, int, int, int] = (0, 0, 0, 0)
    mask_px: int = 0
    pose: Pose | None = None
    z: float | None = None
    views: int = 1
    segmentation: Segmentation | None = field(default=None, repr=False, compare=False)
    dark: np.ndarray | None = field(default=None, repr=False, compare=False)
    labels: np.ndarray | None = field(default=None, repr=False, compare=False)  # ROI: k+1 = defects[k]
    registration: dict | None = None       # the outline correction when registered (vision/register.py)
    gaps: list = field(default_factory=list)   # thin gaps along the lines: Gap
    holes: int | None = None               # round holes (len(defects)); count = holes + the gaps' weight
    normal_look: dict | None = None        # auto: this layer's clean-texture statistics (tail, q50, texture; learned: used the print's)
    gap_labels: np.ndarray | None = field(default=None, repr=False, compare=False)  # ROI: k+1 = gaps[k] (keep_arrays)

    def to_dict(self) -> dict:
        return {
            "count": self.count,
            "defects": [d.to_dict() for d in self.defects],
            "threshold": None if self.threshold is None else round(float(self.threshold), 2),
            "threshold_ratio": None if self.threshold_ratio is None else round(float(self.threshold_ratio), 4),
            "quality": self.quality,
            "judged": self.judged,
            "mode": self.mode,
            "brightness": {k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.brightness.items()},
            "px_per_mm": round(self.px_per_mm, 3),
            "roi": list(self.roi),
            "mask_px": self.mask_px,
            "pose": None if self.pose is None else [round(float(v), 4) for v in self.pose],
            "z": self.z,
            "views": self.views,
            "elapsed_ms": round(self.elapsed_ms, 2),
            **({"registration": self.registration} if self.registration is not None else {}),
            "holes": self.holes,
            **({"normal_look": self.normal_look} if self.normal_look else {}),
            "gaps": [g.to_dict() for g in self.gaps],
        }


# ---------------------------------------------------------------------------
def detect(image: np.ndarray | None, loops: Sequence[Loop], z: float, camera: CameraModel, pose: Pose,
           settings: DetectSettings | None = None, *, excluded: Iterable[str] = (),
           keep_arrays: bool = False, coverage=None, layer_height: float = 0.2,
           filament_diameter: float = 1.75, ignore: np.ndarray | None = None, register=None) -> Detection:
    """Count the holes and gaps of the layer whose external-perimeter `loops` lie at height `z`,
    in `image` taken with the nozzle at `pose`. `coverage`: optionally the layer's extrusion
    moves, to judge only where lines were laid (layers with sparse infill; see segment).
    `ignore`: optionally a full-frame uint8 mask of pixels known not to be print (drawings on
    a figure, a clip in view): left out of the layer. `register`: None (settings.register),
    False, True or a RegisterSettings: align the outline to the photo first
    (vision/register.py); a poor fit is not judged, and defect positions are given in the
    G-code frame."""
    t0 = time.perf_counter()
    s = settings or DetectSettings()

    def verdict(quality: str, seg: Segmentation | None = None, stats: dict | None = None) -> Detection:
        return Detection(None, [], None, quality, False, stats or {}, (time.perf_counter() - t0) * 1e3, s.mode,
                         px_per_mm=seg.px_per_mm if seg else 0.0, roi=seg.roi if seg else (0, 0, 0, 0),
                         pose=tuple(pose), z=z, segmentation=seg if keep_arrays else None)

    bad = _frame_problem(image, camera)
    if bad:
        return verdict(bad)
    if register is None:
        register = s.register
    seg_kw = dict(margin_mm=s.margin_mm, excluded=excluded, coverage=coverage, layer_height=layer_height,
                  filament_diameter=filament_diameter, nozzle_mm=s.nozzle_mm)
    # Registering: this segmentation gives the outline and the frame's quality, the registered
    # one the mask, so this one's erosion is made only if needed to tell "not in view".
    lazy = bool(register) and not keep_arrays and ignore is None
    seg = segment(loops, z, camera, pose, erode=not lazy, **seg_kw)
    if not mask_holds(seg, s.min_mask_px):
        return verdict("layer not in view (no layer pixels inside the frame at this pose)", seg)
    problem, stats = _judge_frame(image, seg, s, ignore)
    gray0, roi0 = stats.pop("_gray", None), seg.roi
    if problem:
        return verdict(problem, seg, stats)
    reg = None
    if register:
        from .register import RegisterSettings, register as _register

        # nothing excluded: the first segmentation projected the same loops (register's own)
        known = {} if excluded else {"contours": seg.contours, "px_per_mm": seg.px_per_mm}
        reg = _register(image, loops, z, camera, pose, register if isinstance(register, RegisterSettings) else None,
                        nozzle_mm=s.nozzle_mm, **known)
        if not reg.ok:
            d = verdict(f"outline not registered: {reg.note or 'poor fit'}; misregistration is not counted as defects", seg, stats)
            d.registration = reg.to_dict()
            return d
        seg = segment(loops, z, camera, pose, warp=reg.matrix(), projected=seg, **seg_kw)
        if seg.empty or int(cv2.countNonZero(seg.mask)) < s.min_mask_px:
            return verdict("layer not in view (no layer pixels inside the frame at this pose)", seg)
        problem, _ = _judge_frame(image, seg, s, ignore, check=False)   # the frame was judged above
        if problem:
            return verdict(problem, seg, stats)
    x0, y0, x1, y1 = seg.roi
    if reg is None and gray0 is not None:
        gray = gray0
    elif gray0 is not None and roi0[0] <= x0 and roi0[1] <= y0 and x1 <= roi0[2] and y1 <= roi0[3]:
        gray = gray0[y0 - roi0[1]:y1 - roi0[1], x0 - roi0[0]:x1 - roi0[0]]   # the registered ROI lies in the first one
    else:
        crop = image[y0:y1, x0:x1]
        gray = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY) if crop.ndim == 3 else crop
    k = s.blur | 1 if s.blur > 1 else 0
    if s.mode == "fixed":
        look = cv2.GaussianBlur(gray, (k, k), 0) if k else gray
        _, dark = cv2.threshold(look, s.threshold, 255, cv2.THRESH_BINARY_INV)
        thr_gray, thr_ratio, core, thin, look_stats, joins = float(s.threshold), None, None, None, None, None
    else:
        # The same smoothing in mm at every scale: `blur` px is meant at the head camera's
        # 35.8 px/mm (sigma 1.1 px for 5 px); a photo at 14 px/mm gets less, one at 60 more.
        sigma = (0.3 * ((k - 1) * 0.5 - 1) + 0.8) * seg.px_per_mm / REF_PX_PER_MM if k else 0.0
        ks = max(3, 2 * int(round(2 * sigma)) + 1)    # +-2 sigma (5 px at 35.8 px/mm, as before)
        look = look0 = cv2.GaussianBlur(gray, (ks, ks), sigma) if sigma >= 0.4 else gray
        if s.glint_mm > 0:   # a glint inside a hole neither splits it nor hides it
            k_g = _odd_px(s.glint_mm, seg.px_per_mm)
            look = cv2.morphologyEx(look, cv2.MORPH_OPEN, np.ones((k_g, k_g), np.uint8))  # square: separable, fast
        dark, thr_ratio, thr_gray, core, thin, look_stats, joins = _auto_dark(look, seg, s)
    cv2.bitwise_and(dark, seg.mask, dst=dark)
    texture = look0 if s.mode == "auto" and (s.ring_cov > 0 or s.ring_contrast > 0) else None
    want = keep_arrays or (s.gaps and s.mode == "auto") or joins is not None
    defects, labels = _components(dark, seg, camera, pose, z, s, want_labels=want, texture=texture, core=core,
                                  look=look if s.mode == "auto" else None)
    if joins is not None and len(defects) > 1:
        defects, labels = _join_pieces(defects, labels, joins, look0 if look0 is not look else None, look, seg,
                                       camera, pose, z)
    gap_labels = np.zeros(seg.mask.shape, np.int32) if keep_arrays else None
    gaps = _gaps(thin, seg, camera, pose, z, s, coverage, texture, paint=gap_labels) if thin is not None else []
    if s.gaps and s.mode == "auto" and defects:
        # Long, narrow defects are gaps along the lines too: sized by length and width.
        elong = _elongated(labels, defects, seg, camera, pose, z, s, coverage)
        if elong:
            if gap_labels is not None:
                for j, (k, _) in enumerate(elong):
                    gap_labels[labels == k + 1] = len(gaps) + j + 1
            gaps += [g for _, g in elong]
            drop = {k for k, _ in elong}
            keep_ids = [k for k in range(len(defects)) if k not in drop]
            if labels is not None:
                lut = np.zeros(len(defects) + 1, np.int32)
                lut[[k + 1 for k in keep_ids]] = np.arange(1, len(keep_ids) + 1, dtype=np.int32)
                labels = lut[labels]
            defects = [defects[k] for k in keep_ids]
    if not keep_arrays:
        labels = None
    if reg is not None and (defects or gaps):
        from .register import to_gcode_frame

        g = to_gcode_frame(np.array([[d.x_mm, d.y_mm] for d in defects + gaps]), z, camera, pose, reg)
        for d, (gx, gy) in zip(defects + gaps, g):
            dx, dy = float(gx) - d.x_mm, float(gy) - d.y_mm
            d.x_mm, d.y_mm = float(gx), float(gy)
            if isinstance(d, Defect):
                d.bbox_mm = (d.bbox_mm[0] + dx, d.bbox_mm[1] + dy, d.bbox_mm[2] + dx, d.bbox_mm[3] + dy)
    count = len(defects) + sum(gp.weight for gp in gaps)
    return Detection(count, defects, thr_gray, "ok", True, stats, (time.perf_counter() - t0) * 1e3, s.mode,
                     threshold_ratio=thr_ratio, px_per_mm=seg.px_per_mm, roi=seg.roi,
                     mask_px=int(cv2.countNonZero(seg.mask)), pose=tuple(pose), z=z,
                     segmentation=seg if keep_arrays else None, dark=dark if keep_arrays else None,
                     labels=labels, registration=None if reg is None else {**reg.to_dict()},
                     gaps=gaps, holes=len(defects), normal_look=look_stats, gap_labels=gap_labels)


def _judge_frame(image: np.ndarray, seg: Segmentation, s: DetectSettings, ignore, check: bool = True
                 ) -> tuple[str | None, dict]:
    """Apply `ignore` to the segmentation and check the frame's quality on the layer's pixels."""
    x0, y0, x1, y1 = seg.roi
    if ignore is not None:
        if ignore.shape[:2] != image.shape[:2]:
            raise ValueError("ignore mask must have the frame's size")
        keep = cv2.compare(ignore[y0:y1, x0:x1], 0, cv2.CMP_EQ)
        cv2.bitwise_and(seg.mask, keep, dst=seg.mask)
        cv2.bitwise_and(seg.layer_mask, keep, dst=seg.layer_mask)
        if int(cv2.countNonZero(seg.mask)) < s.min_mask_px:
            return "layer not in view (all of it is ignored)", {}
    if not check:
        return None, {}
    crop = image[y0:y1, x0:x1]
    gray = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY) if crop.ndim == 3 else crop
    stats = _brightness(gray, seg, s)
    problem = _quality_problem(stats, s)
    stats["_gray"] = gray
    return problem, stats


def detect_layer(image, layer, camera: CameraModel, pose: Pose, settings: DetectSettings | None = None,
                 **kw) -> Detection:
    """`detect` for a gcode.model.Layer (its loops at its z)."""
    return detect(image, layer.loops, layer.z, camera, pose, settings, **kw)


# ---- frame quality --------------------------------------------------------
def _frame_problem(image, camera: CameraModel) -> str | None:
    if image is None:
        return "no frame (the camera returned nothing)"
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
        return "not an 8-bit image"
    if image.ndim == 3 and image.shape[2] != 3:
        return f"expected a BGR image, got {image.shape[2]} channels"
    h, w = image.shape[:2]
    if (w, h) != tuple(camera.image_size):
        return f"wrong frame size {w}x{h} (the calibration is for {camera.width}x{camera.height})"
    return None


def _hist_percentiles(hist: np.ndarray, qs: Sequence[float]) -> list[float]:
    c = np.cumsum(hist.ravel())
    total = c[-1]
    if total <= 0:
        return [0.0 for _ in qs]
    return [float(np.searchsorted(c, q * total)) for q in qs]


def _brightness(gray: np.ndarray, seg: Segmentation, s: DetectSettings) -> dict:
    hist = cv2.calcHist([gray], [0], seg.layer_mask, [256], [0, 256]).ravel()
    n = float(hist.sum())
    p1, p50, p99 = _hist_percentiles(hist, (0.01, 0.5, 0.99))
    # Contrast for the sharpness scale: the layer against its surroundings (bed, chambers).
    p_lo = _hist_percentiles(cv2.calcHist([gray], [0], None, [256], [0, 256]).ravel(), (0.02,))[0]
    mean = float((hist * np.arange(256)).sum() / n) if n else 0.0
    return {
        "mean": mean, "median": p50, "p1": p1, "p99": p99,
        "saturated": float(hist[250:].sum() / n) if n else 0.0,
        "sharpness": _sharpness(gray, seg.layer_mask, seg.px_per_mm, p99 - min(p1, p_lo)),
        "layer_px": int(n),
    }


def _sharpness(gray: np.ndarray, layer_mask: np.ndarray, px_per_mm: float, contrast: float) -> float:
    """Edge-sharpness ratio, independent of gain and contrast: strong gradients (the layer's
    edges and line texture) after a light smoothing (sigma 1) over the same after a heavy one
    (sigma 3), at half resolution. A sharp frame loses much to the heavy smoothing (1.8-2.6
    at 0.6-2 px camera blur, ~1.5-1.7 at 4 px); a blurred one less (~1.3 at 6 px, ~1.2 at 8)."""
    h, w = gray.shape
    if h < 8 or w < 8:
        return 0.0
    small = cv2.resize(gray[: h // 2 * 2, : w // 2 * 2], (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    r = max(2, int(round(0.4 * px_per_mm / 2)))          # reach the layer's outer edge
    region = cv2.dilate(layer_mask[: h // 2 * 2: 2, : w // 2 * 2: 2], np.ones((2 * r + 1, 2 * r + 1), np.uint8))
    if cv2.countNonZero(region) < 20:
        return 0.0
    alpha = 32.0 / max(contrast, 4.0)                      # a full step -> ~128 in the L1 Sobel
    out = []
    for sigma in (1.0, 3.0):
        g = cv2.GaussianBlur(small, (0, 0), sigma)
        gx = cv2.convertScaleAbs(cv2.Sobel(g, cv2.CV_16S, 1, 0, ksize=3), alpha=alpha)
        gy = cv2.convertScaleAbs(cv2.Sobel(g, cv2.CV_16S, 0, 1, ksize=3), alpha=alpha)
        mag = cv2.add(gx, gy)
        hist = cv2.calcHist([mag], [0], region, [256], [0, 256]).ravel()
        out.append(_hist_percentiles(hist, (0.99,))[0] + 0.5)
    return out[0] / out[1]


def _quality_problem(st: dict, s: DetectSettings) -> str | None:
    if st["p99"] < s.black_level:
        return f"black frame (99% of the layer is below gray {s.black_level:g}: light off or lens covered?)"
    if st["saturated"] > s.saturated_fraction:
        return f"overexposed frame ({st['saturated']:.0%} of the layer saturated: lower the exposure or light)"
    if st["p99"] - st["p1"] < 4:
        return "flat frame (no contrast on the layer: camera returned a blank image?)"
    if st["sharpness"] < s.min_sharpness:
        return f"blurred frame (sharpness {st['sharpness']:.2f} < {s.min_sharpness:g}: head still moving or out of focus?)"
    return None


# ---- the auto threshold ---------------------------------------------------
def _auto_dark(look: np.ndarray, seg: Segmentation, s: DetectSettings):
    """Dark pixels relative to the layer's local normal look; returns (dark mask, ratio, gray,
    core mask or None: with hysteresis, a piece of `dark` counts only if it holds a core pixel)."""
    mask = seg.mask
    joins = None
    h, w = look.shape
    f = max(2, int(round(seg.px_per_mm / 4)))              # ~0.25 mm per coarse pixel
    ksz = max(3, int(round(s.background_mm * seg.px_per_mm / f)) | 1)
    bg = _background(look, mask, f, ksz)
    # ratio = look / local normal look, as uint8 with 1.0 -> 128 (histogram statistics, fast)
    # (stretched over the whole ROI: the last partial cell shifts it < 0.25 mm, nothing at a 2.5 mm window)
    inv = cv2.resize((128.0 / np.maximum(bg, 1.0)).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    r8 = cv2.multiply(look, inv, dtype=cv2.CV_8U)
    hist = cv2.calcHist([r8], [0], mask, [256], [0, 256]).ravel()
    q50 = _hist_percentiles(hist, (0.5,))[0] / 128.0
    if s.open_mm > 0:
        # Grey closing fills dark structures thinner than open_mm (the valleys between lines,
        # specks). Thresholding commutes with it: {closed < t} is the opening of {r < t}, so
        # both the texture statistics and the defect mask below see the same blob-like darks.
        k_o = _open_px(s.open_mm, seg.px_per_mm)
        raw = r8
        if k_o:
            r8 = cv2.morphologyEx(r8, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k_o, k_o)))
    else:
        raw = None
    # Stage 1: blobs darker than the contrast floor are defect candidates; the layer's clean
    # texture is what is left once they and their blurred rims are set aside.
    _, cand = cv2.threshold(r8, q50 * (1 - s.auto_contrast) * 128.0, 255, cv2.THRESH_BINARY_INV)
    cv2.bitwise_and(cand, mask, dst=cand)
    rim = max(3, int(round(0.3 * seg.px_per_mm)))
    # mask minus the dilated candidates (0/255 masks: a saturating subtract is "and not", in one
    # pass), dilated only around the candidates' box: they are few (the same pixels)
    clean = mask.copy()
    X0, Y0, X1, Y1 = _box(cand, rim)
    if X1 > X0:
        cv2.subtract(mask[Y0:Y1, X0:X1], cv2.dilate(cand[Y0:Y1, X0:X1], np.ones((2 * rim + 1, 2 * rim + 1), np.uint8)),
                     dst=clean[Y0:Y1, X0:X1])
    ch = cv2.calcHist([r8], [0], clean, [256], [0, 256]).ravel()
    tail = _hist_percentiles(ch, (s.auto_tail,))[0] / 128.0 if ch.sum() > 50 else 0.5 * q50
    look_stats = {"tail": round(tail / max(q50, 1e-6), 4), "q50": round(q50, 4),
                  "texture": round(_texture(ch), 4), "layer_tail": round(tail / max(q50, 1e-6), 4)}
    if s.learned and s.learned.get("tail"):
        # The print's normal look, learned from its clean layers (vision/look.py): the darkest
        # clean texture of this filament, light and camera, steadier than one layer's estimate.
        tail = float(s.learned["tail"]) * q50
        look_stats["tail"] = round(float(s.learned["tail"]), 4)
        look_stats["learned"] = True
    # Stage 2: just below the darkest clean texture, never closer than the contrast floor to
    # the normal look, never so low that only black counts.
    t = min(tail - s.auto_gap, q50 * (1 - s.auto_contrast))
    t = max(t, q50 * (1 - s.auto_max_contrast))
    _, dark = cv2.threshold(r8, t * 128.0, 255, cv2.THRESH_BINARY_INV)
    core = None
    weak = None
    reach = 0
    if s.grow > 0 and cv2.countNonZero(dark):
        # Hysteresis: a defect's core is clearly dark (below t); its extent is where it stays
        # darker than t_grow, within grow_mm of the core (a small dot at a low scale is a core
        # of 2 px inside 10 px that are still well below the normal look).
        tg = t + s.grow * (q50 - t)
        _, weak = cv2.threshold(r8, tg * 128.0, 255, cv2.THRESH_BINARY_INV)
        reach = max(1, int(round(s.grow_mm * seg.px_per_mm)))
        if s.join:
            joins = weak             # before the reach: what joins pieces of one hole (_join_pieces)
        core = dark                  # pieces of the result without a core pixel are dropped in _select
    # one gap seen in pieces (lines of the layer below cross it) is one defect: the closing
    k_c = _odd_px(s.close_mm, seg.px_per_mm) if s.close_mm > 0 else 0
    # What comes next (the hysteresis' reach, the closing) is only looked at on the mask (and
    # within 2 px of it where `thin` takes the closed darks out), so it is computed only around
    # the dark pixels near there: the bed around the layer is dark too, and large.
    need = mask if core is not None or not (s.gaps and raw is not None) else cv2.dilate(mask, np.ones((5, 5), np.uint8))
    dark = _near_mask(dark if weak is None else weak, core, need, reach, k_c)
    look_level = float(order.median(bg[bg > 0])) if np.any(bg > 0) else 0.0
    thin = None
    if s.gaps and raw is not None:
        # Thin dark gaps: darker than the cut-off before the closing, gone after it (narrower
        # than open_mm), away from the blob-like darks.
        _, thin = cv2.threshold(raw, t * 128.0, 255, cv2.THRESH_BINARY_INV)
        blobs = dark if core is None else core
        cv2.subtract(thin, cv2.dilate(blobs, np.ones((5, 5), np.uint8)), dst=thin)
    return dark, float(t), float(t * look_level), core, thin, look_stats, joins


def _box(img: np.ndarray, pad: int) -> tuple[int, int, int, int]:
    """The bounding box (x0, y0, x1, y1) of `img`'s set pixels grown by `pad`, clipped to the
    image; x1 = x0 when none is set."""
    bx, by, bw, bh = cv2.boundingRect(img)
    if bw == 0 or bh == 0:
        return 0, 0, 0, 0
    H, W = img.shape[:2]
    return max(0, bx - pad), max(0, by - pad), min(W, bx + bw + pad), min(H, by + bh + pad)


def _near_mask(src: np.ndarray, core: np.ndarray | None, need: np.ndarray, reach: int, k_c: int) -> np.ndarray:
    """X = src, and (with a `core`) src within a (2 reach + 1) square of a core pixel; then X
    closed with the k_c ellipse (k_c = 0: none). Exact on the pixels of `need`, zero far from
    them: the full-ROI result would differ only off `need`.

    Why it is exact: the closing at p depends on X within 2 r of p (r = k_c // 2; the
    ellipse fits in a (2 r + 1) square), and is set only where X lies within r. So on `need`
    everything comes from the box T of src's pixels within r of `need`, grown by r; computing
    in T grown by 2 r more (the dilation of the core in that grown by `reach`) gives the same
    numbers on T as over the whole ROI; where the box meets the ROI's edge, so does the
    whole-ROI computation, with the same border."""
    H, W = src.shape
    r = k_c // 2
    near = cv2.dilate(need, np.ones((2 * r + 1, 2 * r + 1), np.uint8)) if r else need
    out = np.zeros((H, W), np.uint8)
    tx0, ty0, tx1, ty1 = _box(cv2.bitwise_and(src, near), r)
    if tx1 <= tx0:
        return out
    ax0, ay0, ax1, ay1 = max(0, tx0 - 2 * r), max(0, ty0 - 2 * r), min(W, tx1 + 2 * r), min(H, ty1 + 2 * r)
    x = src[ay0:ay1, ax0:ax1]
    if core is not None:
        cx0, cy0, cx1, cy1 = max(0, ax0 - reach), max(0, ay0 - reach), min(W, ax1 + reach), min(H, ay1 + reach)
        grown = cv2.dilate(core[cy0:cy1, cx0:cx1], np.ones((2 * reach + 1, 2 * reach + 1), np.uint8))
        x = cv2.bitwise_and(x, grown[ay0 - cy0:ay1 - cy0, ax0 - cx0:ax1 - cx0])
    if k_c:
        x = cv2.morphologyEx(x, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k_c, k_c)))
    out[ty0:ty1, tx0:tx1] = x[ty0 - ay0:ty1 - ay0, tx0 - ax0:tx1 - ax0]
    return out


def _texture(hist: np.ndarray) -> float:
    """Spread of the clean layer's ratio (1.0 = 128): std over mean of the histogram."""
    n = float(hist.sum())
    if n <= 0:
        return 0.0
    v = np.arange(len(hist), dtype=np.float64)
    m = float((hist * v).sum() / n)
    return float(np.sqrt(max(0.0, (hist * (v - m) ** 2).sum() / n)) / max(m, 1e-6))


def _open_px(mm: float, px_per_mm: float) -> int:
    """The closing that removes dark lines thinner than `mm`: the nearest odd kernel, or none (0)
    where `mm` is under 2.5 px (below ~16 px/mm for 0.16 mm). The smallest closing, 3 px, would
    there fill dots of 0.2-0.3 mm, which are holes; valleys that thin are already blurred away."""
    return 0 if mm * px_per_mm < 2.5 else _odd_px(mm, px_per_mm)


def _odd_px(mm: float, px_per_mm: float) -> int:
    """A kernel `mm` across, in px: the nearest odd size, at least 3 (the same mm at every scale)."""
    return max(3, int(round((mm * px_per_mm - 1) / 2)) * 2 + 1)


def _background(look: np.ndarray, mask: np.ndarray, f: int, ksz: int) -> np.ndarray:
    """The layer's local normal look on a coarse grid (f px per cell): a masked local mean
    over `ksz` cells, then again without the cells clearly darker than it or than the 4x
    wider mean (a hole must not pull its own background down). Where too few layer pixels count (inside a big hole,
    say) a 4x wider window fills in, then the layer's overall mean."""
    h, w = look.shape
    hc, wc = max(1, h // f), max(1, w // f)
    lk, mk = look[:hc * f, :wc * f], mask[:hc * f, :wc * f]
    if lk.shape[0] < f or lk.shape[1] < f:
        lk = cv2.resize(look, (wc * f, hc * f), interpolation=cv2.INTER_NEAREST)
        mk = cv2.resize(mask, (wc * f, hc * f), interpolation=cv2.INTER_NEAREST)
    m01 = cv2.resize(mk, (wc, hc), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    masked = cv2.bitwise_and(lk, mk)
    mean = cv2.resize(masked, (wc, hc), interpolation=cv2.INTER_AREA).astype(np.float32)
    num = mean                                             # = cell mean of look x layer fraction
    cell = num / np.maximum(m01, 1e-6)                     # cell mean over its layer pixels
    bg = _local_mean(num, m01, ksz)
    # A big hole pulls the local mean down towards itself; the 4x wider window much less.
    wide = _local_mean(num, m01, 4 * ksz + 1)
    keep = m01 * (cell > 0.75 * np.maximum(bg, wide))
    return _local_mean(cell * keep, keep, ksz)


def _local_mean(num: np.ndarray, den: np.ndarray, ksz: int) -> np.ndarray:
    out = None
    need = None
    for k in (ksz, 4 * ksz + 1):
        nb = cv2.boxFilter(num, -1, (k, k), normalize=True, borderType=cv2.BORDER_CONSTANT)
        db = cv2.boxFilter(den, -1, (k, k), normalize=True, borderType=cv2.BORDER_CONSTANT)
        est = nb / np.maximum(db, 1e-6)
        weak = db < 0.08
        if out is None:
            out, need = est, weak
        else:
            out[need] = est[need]
            need &= weak
        if not np.any(need):
            return out.astype(np.float32)
    total = float(den.sum())
    out[need] = float(num.sum() / total) if total > 0 else 0.0
    return out.astype(np.float32)


# ---- components -----------------------------------------------------------
def _components(dark: np.ndarray, seg: Segmentation, camera: CameraModel, pose: Pose, z: float,
                s: DetectSettings, want_labels: bool = False, texture: np.ndarray | None = None,
                core: np.ndarray | None = None, look: np.ndarray | None = None) -> tuple[list[Defect], np.ndarray | None]:
    defects, ids, lab, (bx, by) = _select(dark, seg, camera, pose, z, s, core)
    if texture is not None and defects:
        keep = _smooth_surroundings(texture, seg, lab, (bx, by), ids, defects, s)
        defects, ids = [d for d, k in zip(defects, keep) if k], ids[keep]
    extra = None
    if look is not None and s.split_mm > 0 and lab.size:
        extra = _split_rejected(look, seg, lab, (bx, by), ids, s)
    if extra is not None:
        # Pieces of rejected dark regions that are holes of their own (a pore merged with the
        # soft dark side of the frame): judged like every other candidate.
        more, mids, mlab, (mx, my) = _select(extra, seg, camera, pose, z, s)
        if texture is not None and more:
            keep = _smooth_surroundings(texture, seg, mlab, (mx, my), mids, more, s)
            more, mids = [d for d, k in zip(more, keep) if k], mids[keep]
    else:
        more = []
    if not want_labels:
        return defects + more, None
    out = np.zeros(dark.shape, np.int32)
    _paint(out, lab, (bx, by), ids, defects, seg.roi, 1)
    if more:
        _paint(out, mlab, (mx, my), mids, more, seg.roi, len(defects) + 1)
    return defects + more, out


def _join_pieces(defects: list, labels: np.ndarray, joins: np.ndarray, look0: np.ndarray | None, look: np.ndarray,
                 seg: Segmentation, camera: CameraModel, pose: Pose, z: float) -> tuple[list, np.ndarray]:
    """Accepted pieces that one darker-than-the-look region holds (`joins`: the hysteresis'
    weak mask before its reach limit, and the glints the opening took out of `look0`) are one
    hole: a glint or a fainter stretch inside a pore neither splits it nor makes it count
    twice. The joined defect is the union of the pieces. Only pieces within 2 mm of each other
    (boxes grown by 1 mm overlap), looked at in that box: a region that leaves the box, or is
    much larger than its pieces, is no thin bridge and joins nothing."""
    pad = max(3, int(round(seg.px_per_mm)))
    H, W = labels.shape
    box = np.array([(d.bbox_px[0] - seg.roi[0] - pad, d.bbox_px[1] - seg.roi[1] - pad,
                     d.bbox_px[0] + d.bbox_px[2] - seg.roi[0] + pad, d.bbox_px[1] + d.bbox_px[3] - seg.roi[1] + pad)
                    for d in defects])
    parent = list(range(len(defects)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    near = (box[:, None, 0] < box[None, :, 2]) & (box[None, :, 0] < box[:, None, 2]) & \
           (box[:, None, 1] < box[None, :, 3]) & (box[None, :, 1] < box[:, None, 3])
    for i, j in zip(*np.nonzero(np.triu(near, 1))):
        parent[root(int(i))] = root(int(j))
    clusters: dict[int, list[int]] = {}
    for i in range(len(defects)):
        clusters.setdefault(root(i), []).append(i + 1)
    joined: list[list[int]] = []
    for cl in (c for c in clusters.values() if len(c) > 1):
        X0, Y0 = max(0, int(box[np.array(cl) - 1, 0].min())), max(0, int(box[np.array(cl) - 1, 1].min()))
        X1, Y1 = min(W, int(box[np.array(cl) - 1, 2].max())), min(H, int(box[np.array(cl) - 1, 3].max()))
        lab = labels[Y0:Y1, X0:X1]
        jm = cv2.bitwise_and(joins[Y0:Y1, X0:X1], seg.mask[Y0:Y1, X0:X1])
        if look0 is not None:
            lk = look[Y0:Y1, X0:X1]
            # a glint stands out of the sensor's noise too: on a dark layer 20 % of the level is noise
            lim = cv2.convertScaleAbs(lk, alpha=GLINT_RATIO, beta=GLINT_RATIO * NOISE_FLOOR)
            cv2.bitwise_or(jm, cv2.compare(cv2.subtract(look0[Y0:Y1, X0:X1], lk), lim, cv2.CMP_GT), dst=jm)
        jm[lab > 0] = 255
        n_j, jl = cv2.connectedComponents(jm, connectivity=8)
        edge = np.zeros(n_j, bool)       # regions that run out of the box (where the box is not the ROI's edge)
        for cut, line in ((X0 > 0, jl[:, 0]), (Y0 > 0, jl[0, :]), (X1 < W, jl[:, -1]), (Y1 < H, jl[-1, :])):
            if cut:
                edge[line] = True
        size = np.bincount(jl.ravel(), minlength=n_j)
        which = np.zeros(len(defects) + 1, np.int64)
        sel = lab > 0
        which[lab[sel]] = jl[sel]        # every pixel of a piece lies in one region
        groups: dict[int, list[int]] = {}
        for k in cl:
            groups.setdefault(int(which[k]), []).append(k)
        for j, g in groups.items():
            if len(g) > 1 and not edge[j] and size[j] <= JOIN_MAX_RATIO * sum(defects[k - 1].area_px for k in g):
                joined.append(g)
    if not joined:
        return defects, labels
    done = {k for g in joined for k in g}
    groups = {k: [k] for k in range(1, len(defects) + 1) if k not in done}
    groups.update({g[0]: g for g in joined})
    lut = np.zeros(len(defects) + 1, np.int32)
    out = []
    for g in sorted(groups.values()):
        lut[g] = len(out) + 1
        if len(g) == 1:
            out.append(defects[g[0] - 1])
            continue
        ds = [defects[k - 1] for k in g]
        a = np.array([d.area_px for d in ds], float)
        c = np.array([d.centroid_px for d in ds]).T @ a / a.sum()
        bed = camera.pixel_to_bed(c.reshape(1, 2), pose, z)[0]
        x0 = min(d.bbox_px[0] for d in ds)
        y0 = min(d.bbox_px[1] for d in ds)
        x1 = max(d.bbox_px[0] + d.bbox_px[2] for d in ds)
        y1 = max(d.bbox_px[1] + d.bbox_px[3] for d in ds)
        out.append(Defect(centroid_px=(float(c[0]), float(c[1])), x_mm=float(bed[0]), y_mm=float(bed[1]),
                          area_px=int(a.sum()), area_mm2=float(sum(d.area_mm2 for d in ds)),
                          bbox_px=(int(x0), int(y0), int(x1 - x0), int(y1 - y0)),
                          bbox_mm=(min(d.bbox_mm[0] for d in ds), min(d.bbox_mm[1] for d in ds),
                                   max(d.bbox_mm[2] for d in ds), max(d.bbox_mm[3] for d in ds))))
    return out, lut[labels]


def _paint(out: np.ndarray, lab: np.ndarray, origin, ids, defects, roi, first: int) -> None:
    """out = first + k on the pixels of component ids[k] of `lab` (at `origin` in the ROI), each
    painted within its own box: a few small windows instead of a lookup over the whole box."""
    ox, oy = origin
    for k, (cid, d) in enumerate(zip(ids, defects)):
        x, y, w, h = d.bbox_px
        x, y = x - roi[0], y - roi[1]
        out[y:y + h, x:x + w][lab[y - oy:y - oy + h, x - ox:x - ox + w] == cid] = first + k


def _split_rejected(look: np.ndarray, seg: Segmentation, lab: np.ndarray, origin, kept_ids, s: DetectSettings):
    """Dark regions rejected as a whole (too large, rough or soft-edged surroundings: the dark
    side of a vignetted frame, an out-of-focus object) may hold a hole that merged with them.
    Within each such region, the pixels much darker than a grey closing `split_mm` wide (a
    black top-hat: dark things narrower than split_mm, whatever the slow light around them)
    are candidates again. Returns a mask of those pixels in the ROI, or None."""
    bx, by = origin
    ppm = seg.px_per_mm
    n = int(lab.max()) + 1
    if n <= 1:
        return None
    areas = np.bincount(lab.ravel(), minlength=n)
    areas[0] = 0
    areas[np.asarray(kept_ids, np.int64)] = 0
    lo_px = s.area_px(ppm)[0]
    big = np.nonzero(areas >= 4 * lo_px)[0]
    if len(big) == 0:
        return None
    k = _odd_px(s.split_mm, ppm)
    se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    H, W = look.shape
    extra = np.zeros((H, W), np.uint8)
    pad = k
    for cid in big:
        ys, xs = np.nonzero(lab == cid)
        x0, x1, y0, y1 = xs.min() + bx, xs.max() + bx + 1, ys.min() + by, ys.max() + by + 1
        X0, Y0, X1, Y1 = max(0, x0 - pad), max(0, y0 - pad), min(W, x1 + pad), min(H, y1 + pad)
        crop = look[Y0:Y1, X0:X1]
        closed = cv2.morphologyEx(crop, cv2.MORPH_CLOSE, se)
        dark = crop.astype(np.float32) < (1.0 - s.auto_contrast) * closed.astype(np.float32)
        comp = np.zeros_like(dark)
        comp[ys + by - Y0, xs + bx - X0] = True
        extra[Y0:Y1, X0:X1][dark & comp] = 255
    cv2.bitwise_and(extra, seg.mask, dst=extra)
    return extra if cv2.countNonZero(extra) else None


def _select(dark: np.ndarray, seg: Segmentation, camera: CameraModel, pose: Pose, z: float,
            s: DetectSettings, core: np.ndarray | None = None):
    """(defects, their component ids, label image of the dark pixels' box, that box's origin)."""
    bx, by, bw_, bh_ = cv2.boundingRect(dark)
    none = ([], np.zeros(0, np.int64), np.zeros((0, 0), np.int32), (0, 0))
    if bw_ == 0 or bh_ == 0:
        return none
    n, lab, st, cen = cv2.connectedComponentsWithStatsWithAlgorithm(
        np.ascontiguousarray(dark[by:by + bh_, bx:bx + bw_]), 8, cv2.CV_32S, cv2.CCL_GRANA)
    if n <= 1:
        return none
    ids = np.arange(1, n)
    st, cen = st[1:].copy(), cen[1:] + (bx, by)
    cored = None
    if core is not None:
        cc = core[by:by + bh_, bx:bx + bw_]
        cored = np.bincount(lab[cc > 0], minlength=n)[1:] > 0
    st[:, 0] += bx
    st[:, 1] += by
    areas = st[:, cv2.CC_STAT_AREA].astype(float)
    lo_px, hi_px = s.area_px(seg.px_per_mm)
    explicit = s.min_area_px is not None or s.max_area_px is not None
    if explicit:
        sel = (areas >= lo_px) & (areas <= hi_px)
    else:  # generous pixel prefilter; the exact test is in mm^2 with the local scale below
        sel = (areas >= 0.5 * lo_px) & (areas <= 2.0 * hi_px)
    if cored is not None:
        sel &= cored
    if not np.any(sel):
        return [], np.zeros(0, np.int64), lab, (bx, by)
    st, cen, areas, ids = st[sel], cen[sel] + seg.offset, areas[sel], ids[sel]
    bed = camera.pixel_to_bed(cen, pose, z)
    scale2 = _local_scale2(camera, pose, z, bed)
    area_mm2 = areas / scale2
    if not explicit:
        a_lo, a_hi = s.area_mm2
        ok = (area_mm2 >= a_lo) & (area_mm2 <= a_hi)
        st, cen, areas, bed, area_mm2, ids = st[ok], cen[ok], areas[ok], bed[ok], area_mm2[ok], ids[ok]
    if len(st) == 0:
        return [], np.zeros(0, np.int64), lab, (bx, by)
    x, y, bw, bh = (st[:, i].astype(float) + (seg.roi[0] if i == 0 else seg.roi[1] if i == 1 else 0) for i in range(4))
    corners = np.concatenate([np.column_stack([x, y]), np.column_stack([x + bw, y]),
                              np.column_stack([x + bw, y + bh]), np.column_stack([x, y + bh])])
    cb = camera.pixel_to_bed(corners, pose, z).reshape(4, -1, 2)
    out = []
    for i in range(len(st)):
        out.append(Defect(
            centroid_px=(float(cen[i, 0]), float(cen[i, 1])),
            x_mm=float(bed[i, 0]), y_mm=float(bed[i, 1]),
            area_px=int(areas[i]), area_mm2=float(area_mm2[i]),
            bbox_px=(int(x[i]), int(y[i]), int(bw[i]), int(bh[i])),
            bbox_mm=(float(cb[:, i, 0].min()), float(cb[:, i, 1].min()), float(cb[:, i, 0].max()), float(cb[:, i, 1].max())),
        ))
    return out, ids, lab, (bx, by)


def _gap_of(pts: np.ndarray, area_px: int, origin, seg: Segmentation, camera: CameraModel, pose: Pose, z: float,
            s: DetectSettings, lines, bbox) -> Gap | None:
    """A Gap from a component's pixels (ROI coords) when it is long and elongated enough."""
    ppm = seg.px_per_mm
    (cx, cy), (w1, h1), ang = cv2.minAreaRect(pts.astype(np.float32))
    length_px = max(w1, h1) + 1.0
    width_px = max(1.0, area_px / length_px)
    if length_px < s.gap_min_mm * ppm or length_px < s.gap_elongation * width_px:
        return None
    full = np.array([[cx + origin[0] + seg.roi[0], cy + origin[1] + seg.roi[1]]])
    a = math.radians(ang if w1 >= h1 else ang + 90.0)
    end = full + np.array([[math.cos(a), math.sin(a)]]) * (length_px / 2)
    bed = camera.pixel_to_bed(np.vstack([full, end]), pose, z)
    c_mm, e_mm = bed[0], bed[1]
    half = float(np.hypot(*(e_mm - c_mm)))
    scale = half / (length_px / 2)
    bed_ang = math.degrees(math.atan2(e_mm[1] - c_mm[1], e_mm[0] - c_mm[0])) % 180.0
    if lines is not None and len(lines):
        vx, vy = lines.x1 - lines.x0, lines.y1 - lines.y0
        t = np.clip(((c_mm[0] - lines.x0) * vx + (c_mm[1] - lines.y0) * vy) / np.maximum(vx * vx + vy * vy, 1e-12), 0, 1)
        k = int(np.argmin(np.hypot(lines.x0 + t * vx - c_mm[0], lines.y0 + t * vy - c_mm[1])))
        la = math.degrees(math.atan2(vy[k], vx[k])) % 180.0
        if min(abs(la - bed_ang), 180.0 - abs(la - bed_ang)) > s.gap_angle_deg:
            return None                       # across the lines: not a gap between them
    L_mm = 2 * half
    return Gap((float(full[0, 0]), float(full[0, 1])), float(c_mm[0]), float(c_mm[1]), float(L_mm), float(width_px * scale),
               float(bed_ang), int(math.ceil(L_mm / s.gap_unit_mm)), bbox)


def _lines_of(coverage):
    if coverage is None:
        return None
    from .render import Strokes

    return Strokes.of(coverage).extruding()


def _elongated(labels, defects, seg, camera, pose, z, s, coverage) -> list:
    """(index, Gap) for each detected defect that is a long narrow gap."""
    out, lines = [], None
    for k, d in enumerate(defects):
        x, y, w, h = d.bbox_px
        if max(w, h) < 0.7 * s.gap_min_mm * seg.px_per_mm:
            continue
        if lines is None:
            lines = _lines_of(coverage) if coverage is not None else False
        x0, y0 = x - seg.roi[0], y - seg.roi[1]
        ys, xs = np.nonzero(labels[y0:y0 + h, x0:x0 + w] == k + 1)
        g = _gap_of(np.column_stack([xs, ys]), d.area_px, (x0, y0), seg, camera, pose, z, s,
                    lines if lines is not False else None, d.bbox_px)
        if g is not None:
            out.append((k, g))
    return out


def _gaps(thin: np.ndarray, seg: Segmentation, camera: CameraModel, pose: Pose, z: float, s: DetectSettings,
          coverage=None, texture: np.ndarray | None = None, paint: np.ndarray | None = None) -> list[Gap]:
    """Thin dark pieces that are long (>= gap_min_mm) and elongated; with the layer's lines
    (coverage), only those running along the nearest line; with `texture`, only where the
    layer around them looks like a layer (the same test as for holes). `paint` (ROI, int32):
    gets k+1 on the pixels of the k-th gap returned (for scoring a gap by what it covers)."""
    cv2.bitwise_and(thin, seg.mask, dst=thin)
    bx, by, bw, bh = cv2.boundingRect(thin)
    if bw == 0 or bh == 0:
        return []
    n, lab, st, cen = cv2.connectedComponentsWithStats(np.ascontiguousarray(thin[by:by + bh, bx:bx + bw]), connectivity=8)
    L_min = s.gap_min_mm * seg.px_per_mm
    cand = [i for i in range(1, n) if max(st[i, 2], st[i, 3]) >= 0.7 * L_min and st[i, 4] >= 0.5 * L_min]
    lines = _lines_of(coverage) if cand else None
    out: list[Gap] = []
    ids = []
    for i in cand:
        x, y, w, h = st[i, 0], st[i, 1], st[i, 2], st[i, 3]
        ys, xs = np.nonzero(lab[y:y + h, x:x + w] == i)
        g = _gap_of(np.column_stack([xs + x, ys + y]), int(st[i, 4]), (bx, by), seg, camera, pose, z, s, lines,
                    (int(x + bx + seg.roi[0]), int(y + by + seg.roi[1]), int(w), int(h)))
        if g is not None:
            out.append(g)
            ids.append(i)
    if texture is not None and out:
        keep = _smooth_surroundings(texture, seg, lab, (bx, by), np.array(ids), out, s)
        out = [g for g, k in zip(out, keep) if k]
        ids = [i for i, k in zip(ids, keep) if k]
    if paint is not None and out:
        lut = np.zeros(n, np.int32)
        lut[ids] = np.arange(1, len(ids) + 1, dtype=np.int32)
        paint[by:by + bh, bx:bx + bw] = lut[lab]
    return out


def _smooth_surroundings(look: np.ndarray, seg: Segmentation, lab: np.ndarray, origin, ids, defects,
                         s: DetectSettings) -> np.ndarray:
    """For each candidate: does the layer around it (a ring `ring_mm` from its edge, on the
    mask) look like a smooth layer? Spread (std) over median <= `ring_cov`; and the wider
    neighbourhood (out to `texture_mm`, without the other dark candidates) is not rough: its
    median gradient over (its level + NOISE_FLOOR) <= `texture_rough` per mm. A dark spot in a
    rough, glittery or ridged zone is the zone's texture, not a hole."""
    bx, by = origin
    r1 = max(1, int(round(s.ring_mm[0] * seg.px_per_mm)))
    r2 = max(r1 + 2, int(round(s.ring_mm[1] * seg.px_per_mm)))
    r3 = max(r2 + 2, int(round(s.texture_mm * seg.px_per_mm))) if s.texture_mm > 0 else r2
    k5 = np.ones((5, 5), np.uint8)
    H, W = look.shape
    keep = np.ones(len(ids), bool)
    for i, (cid, d) in enumerate(zip(ids, defects)):
        x, y, w, h = d.bbox_px
        x -= seg.roi[0]
        y -= seg.roi[1]
        X0, Y0, X1, Y1 = max(0, x - r2), max(0, y - r2), min(W, x + w + r2 + 1), min(H, y + h + r2 + 1)
        sub = np.zeros((Y1 - Y0, X1 - X0), np.uint8)
        lx0, ly0 = max(X0, bx), max(Y0, by)
        lx1, ly1 = min(X1, bx + lab.shape[1]), min(Y1, by + lab.shape[0])
        sub[ly0 - Y0:ly1 - Y0, lx0 - X0:lx1 - X0] = (lab[ly0 - by:ly1 - by, lx0 - bx:lx1 - bx] == cid).view(np.uint8) * 255
        dist = cv2.distanceTransform(cv2.bitwise_not(sub), cv2.DIST_L2, 3)
        ring = ((dist > r1) & (dist <= r2)).view(np.uint8)
        cv2.bitwise_and(ring, seg.mask[Y0:Y1, X0:X1], dst=ring)
        vals = look[Y0:Y1, X0:X1][ring > 0]
        if len(vals) < 12:
            continue                      # nothing around it to compare with: keep (say so below)
        med = _median_u8(look[Y0:Y1, X0:X1], ring)
        inside = _median_u8(look[Y0:Y1, X0:X1], sub)
        if s.ring_spread == "iqr":
            q1, q3 = np.percentile(vals, (25, 75))
            spread = float(q3 - q1) / 1.349              # the std of a normal with that IQR: glints are outliers
        else:
            spread = float(vals.std())
        # relative to the ring's median (ring_vs "median"), or to the candidate's own contrast
        # against the ring ("contrast": the surroundings vary much less than the hole stands out)
        ref = med if s.ring_vs == "median" else max(med - inside, 0.0)
        if med <= 0 or (s.ring_cov > 0 and spread > s.ring_cov * ref):
            keep[i] = False
            continue
        if s.ring_contrast > 0 and inside > (1 - s.ring_contrast) * med:
            keep[i] = False
            continue
        if s.edge_mm > 0 and med > inside:
            # Edge width = contrast / edge gradient: a hole has a sharp edge (camera blur), the
            # dark side of a vignetted or defocused frame a soft one.
            crop = look[Y0:Y1, X0:X1].astype(np.float32)
            gm = cv2.magnitude(cv2.Sobel(crop, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(crop, cv2.CV_32F, 0, 1, ksize=3)) / 8.0
            band = cv2.subtract(cv2.dilate(sub, k5), cv2.erode(sub, k5))
            g = gm[band > 0]
            if len(g) and (med - inside) / max(float(order.percentile(g, 75)), 1e-3) > max(s.edge_mm * seg.px_per_mm, EDGE_MIN_PX):
                keep[i] = False
                continue
        # last: only candidates that pass everything else pay for the wider window
        if r3 > r2 and s.texture_rough > 0:
            # The neighbourhood's texture at the mm scale, away from every dark candidate: its
            # median gradient relative to its level (per mm, the same at every scale). A
            # glittery zone is rough there; a smooth layer with a pore, or with the slow dark
            # side of a vignetted frame beside it, is not.
            X0, Y0, X1, Y1 = max(0, x - r3), max(0, y - r3), min(W, x + w + r3 + 1), min(H, y + h + r3 + 1)
            lx0, ly0 = max(X0, bx), max(Y0, by)
            lx1, ly1 = min(X1, bx + lab.shape[1]), min(Y1, by + lab.shape[0])
            # (the window around its box, not an exact ring: cheaper, and the same at this scale)
            others = np.zeros((Y1 - Y0, X1 - X0), np.uint8)
            others[ly0 - Y0:ly1 - Y0, lx0 - X0:lx1 - X0] = (lab[ly0 - by:ly1 - by, lx0 - bx:lx1 - bx] > 0).view(np.uint8)
            others = cv2.dilate(others, np.ones((2 * r1 + 1, 2 * r1 + 1), np.uint8))   # itself, the others, their rims
            sel = (others == 0) & (seg.mask[Y0:Y1, X0:X1] > 0)
            if int(sel.sum()) >= 50:
                crop = look[Y0:Y1, X0:X1].astype(np.float32)
                gm = cv2.magnitude(cv2.Sobel(crop, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(crop, cv2.CV_32F, 0, 1, ksize=3)) / 8.0
                lvl = _median_u8(look[Y0:Y1, X0:X1], sel.view(np.uint8))
                # + NOISE_FLOOR: on a dark layer the sensor's noise, which does not scale with the
                # level, would read as roughness
                if float(order.median(gm[sel])) * seg.px_per_mm > s.texture_rough * (lvl + NOISE_FLOOR):
                    keep[i] = False
    return keep


def _median_u8(img: np.ndarray, mask: np.ndarray) -> float:
    """np.median of the uint8 `img` where `mask` is set, from its histogram (exact: the middle
    value, or the mean of the two middle ones; no sort of the pixels)."""
    c = np.cumsum(cv2.calcHist([img], [0], mask, [256], [0, 256]).ravel())
    n = int(c[-1])
    if n == 0:
        return float("nan")
    lo = int(np.searchsorted(c, (n - 1) // 2 + 1))     # the value at rank (n - 1) // 2
    hi = int(np.searchsorted(c, n // 2 + 1))           # ... and at rank n // 2
    return (lo + hi) / 2.0


def _local_scale2(camera: CameraModel, pose: Pose, z: float, bed_xy: np.ndarray) -> np.ndarray:
    """px^2 per mm^2 at each bed point (the Jacobian determinant of the projection there)."""
    d = 0.25
    n = len(bed_xy)
    pts = np.concatenate([bed_xy, bed_xy + (d, 0), bed_xy + (0, d)])
    px = camera.project_xy(pts, z, pose)
    p0, px_, py_ = px[:n], px[n:2 * n], px[2 * n:]
    jx, jy = (px_ - p0) / d, (py_ - p0) / d
    return np.abs(jx[:, 0] * jy[:, 1] - jx[:, 1] * jy[:, 0])


# ---- annotation -----------------------------------------------------------
def annotate(image: np.ndarray, det: Detection, pad_frac: float = 0.15) -> np.ndarray:
    """A crop around the layer: projected contours (green), mask edge (yellow), each defect
    boxed and numbered (red), and the verdict. Needs detect(..., keep_arrays=True)."""
    seg = det.segmentation
    if image is None:
        raise ValueError("no image to annotate")
    out = image.copy() if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if seg is None or seg.roi[2] <= seg.roi[0]:
        x0, y0, x1, y1 = 0, 0, out.shape[1], out.shape[0]
    else:
        x0, y0, x1, y1 = seg.roi
        scale = float(1 << 4)
        for c in seg.contours:
            if len(c) and np.all(np.isfinite(c)):
                pts = np.round(c * scale).astype(np.int32).reshape(-1, 1, 2)
                cv2.polylines(out, [pts], True, (0, 220, 0), 2, cv2.LINE_AA, shift=4)
        if seg.mask.size:
            edges, _ = cv2.findContours(seg.mask, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE, offset=(x0, y0))
            cv2.drawContours(out, edges, -1, (0, 220, 255), 1, cv2.LINE_AA)
    for i, d in enumerate(det.defects, 1):
        bx, by, bw, bh = d.bbox_px
        cv2.rectangle(out, (bx - 3, by - 3), (bx + bw + 3, by + bh + 3), (0, 0, 255), 2)
        cv2.putText(out, str(i), (bx + bw + 6, by + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (0, 0, 255), 2, cv2.LINE_AA)
    px, py = int((x1 - x0) * pad_frac) + 40, int((y1 - y0) * pad_frac) + 60
    cx0, cy0 = max(0, x0 - px), max(0, y0 - py)
    cx1, cy1 = min(out.shape[1], x1 + px), min(out.shape[0], y1 + py)
    crop = out[cy0:cy1, cx0:cx1].copy()
    label = f"{det.count} defects ({det.mode})" if det.judged else f"cannot judge: {det.quality}"
    cv2.putText(crop, label[:90], (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
    return crop
