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
from .candidates import (
    DARK_LAYER,
    GLINT_RATIO,
    NOISE_FLOOR,
    Defect,
    bed_through,
    components,
    elongated_gaps,
    join_pieces,
    odd_px,
    open_px,
    thin_gaps,
)
from .grooves import Grooves, groove_depth
from .segment import DEFAULT_MARGIN_MM, Segmentation, mask_holds, segment

MODES = ("fixed", "auto")
REF_PX_PER_MM = 35.8      # the paper's head camera: pixel settings are meant at this scale
PIT_STREAK = 2.0          # _fill_pits: a glint this many times longer than wide is a streak along a line, no pit's floor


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
    ring_cov_dark: float = 0.4            # auto: on a dark layer the ring's low-side spread <= this x the candidate's depth below it (0 = ring_cov there too)
    ring_low: float = 0.3                 # auto: on a bright layer a ring rougher than ring_cov still passes when its low-side spread <= this x the candidate's depth below it (0 = off)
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
    pit_enclosed: float = 0.5             # auto: a glint whose surroundings are at least this fraction dark is a pit's floor (0 = off)
    groove_depth: float = 0.25            # auto, with the layer's lines (coverage): grooves this much darker than the line tops (over top + 32 gray) = under-extruded layer (0 = off)
    bed_chroma: float = 12.0              # auto: where the bed's colour (Lab a*b*) differs this much from the layer's, the bed seen through it is a defect (0 = off)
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
        if not 0 <= self.glint_mm <= 1 or not 0 <= self.ring_cov <= 2 or not 0 <= self.ring_cov_dark <= 2 \
                or not 0 <= self.ring_low <= 2:
            raise ValueError(f"glint_mm must be 0..1, ring_cov, ring_cov_dark and ring_low 0..2, got {self.glint_mm}, "
                             f"{self.ring_cov}, {self.ring_cov_dark}, {self.ring_low}")
        if not 0 <= self.groove_depth < 1:
            raise ValueError(f"groove_depth must be 0..1 (0 = off; a fraction of the line tops' look), got {self.groove_depth}")
        if not 0 <= self.bed_chroma <= 100:
            raise ValueError(f"bed_chroma must be 0..100 (Lab a*b* units), got {self.bed_chroma}")
        if not 0 <= self.pit_enclosed <= 1:
            raise ValueError(f"pit_enclosed must be 0..1 (a fraction of a glint's surroundings), got {self.pit_enclosed}")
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
    underextrusion: Grooves | None = None  # with the layer's lines: the grooves between them (vision/grooves.py); its weight is in count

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
            **({"underextrusion": self.underextrusion.to_dict()} if self.underextrusion is not None else {}),
        }


# ---------------------------------------------------------------------------
def detect(image: np.ndarray | None, loops: Sequence[Loop], z: float, camera: CameraModel, pose: Pose,
           settings: DetectSettings | None = None, *, excluded: Iterable[str] = (),
           keep_arrays: bool = False, coverage=None, layer_height: float = 0.2,
           filament_diameter: float = 1.75, ignore: np.ndarray | None = None, register=None,
           lines=None) -> Detection:
    """Count the holes and gaps of the layer whose external-perimeter `loops` lie at height `z`,
    in `image` taken with the nozzle at `pose`. `coverage`: optionally the layer's extrusion
    moves, to judge only where lines were laid (layers with sparse infill; see segment).
    `ignore`: optionally a full-frame uint8 mask of pixels known not to be print (drawings on
    a figure, a clip in view): left out of the layer. `register`: None (settings.register),
    False, True or a RegisterSettings: align the outline to the photo first
    (vision/register.py); a poor fit is not judged, and defect positions are given in the
    G-code frame. `lines`: where no `coverage` is given, the layer's lines for the groove test
    only (a photo's own, vision/grooves.photo_lines)."""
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
                        nozzle_mm=s.nozzle_mm, ignore=ignore, **known)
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
            k_g = odd_px(s.glint_mm, seg.px_per_mm)
            look = cv2.morphologyEx(look, cv2.MORPH_OPEN, np.ones((k_g, k_g), np.uint8))  # square: separable, fast
        pits = (look0, k_g) if s.glint_mm > 0 and s.pit_enclosed > 0 else None
        dark, thr_ratio, thr_gray, core, thin, look_stats, joins = _auto_dark(look, seg, s, pits)
    cv2.bitwise_and(dark, seg.mask, dst=dark)
    texture = look0 if s.mode == "auto" and (s.ring_cov > 0 or s.ring_contrast > 0) else None
    # A dark layer (black filament: speculars, as bright as on white, are most of its look) is
    # judged on the look without them, and its ring by its low side (candidates._smooth_surroundings).
    opened = look if texture is not None and stats.get("median", 255.0) < DARK_LAYER else None
    want = keep_arrays or (s.gaps and s.mode == "auto") or joins is not None
    defects, labels = components(dark, seg, camera, pose, z, s, want_labels=want, texture=texture, core=core,
                                  look=look if s.mode == "auto" else None, opened=opened)
    if joins is not None and len(defects) > 1:
        defects, labels = join_pieces(defects, labels, joins, look0 if look0 is not look else None, look, seg,
                                       camera, pose, z)
    if s.mode == "auto":
        # The bed seen through the layer (a first layer's holes and gaps where the bed is about as
        # bright as the filament): its own components, judged by size; the ring tests are gray ones.
        near = bed_through(image, seg, dark, s)
        if near is not None:
            more, mlabels = components(near, seg, camera, pose, z, s, want_labels=labels is not None)
            if more:
                if labels is not None:
                    sel = mlabels > 0
                    labels[sel] = mlabels[sel] + len(defects)
                defects = defects + more
    gap_labels = np.zeros(seg.mask.shape, np.int32) if keep_arrays else None
    gaps = thin_gaps(thin, seg, camera, pose, z, s, coverage, texture, paint=gap_labels, opened=opened) \
        if thin is not None else []
    if s.gaps and s.mode == "auto" and defects:
        # Long, narrow defects are gaps along the lines too: sized by length and width.
        elong = elongated_gaps(labels, defects, seg, camera, pose, z, s, coverage)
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
    under = None
    along = coverage if coverage is not None else lines
    if s.mode == "auto" and along is not None and s.groove_depth > 0:
        # A layer under-extruded everywhere: grooves along its lines (a layer-level test; the
        # blurred look, before the glint opening, which erases lines narrower than glint_mm).
        under = groove_depth(look0, seg, along, camera, pose, z, s, layer_height=layer_height,
                             filament_diameter=filament_diameter, warp=None if reg is None else reg.matrix())
        if under is not None and reg is not None:
            from .register import to_gcode_frame

            (gx, gy), = to_gcode_frame(np.array([[under.x_mm, under.y_mm]]), z, camera, pose, reg)
            under.x_mm, under.y_mm = float(gx), float(gy)
    count = len(defects) + sum(gp.weight for gp in gaps) + (under.weight if under is not None else 0)
    return Detection(count, defects, thr_gray, "ok", True, stats, (time.perf_counter() - t0) * 1e3, s.mode,
                     threshold_ratio=thr_ratio, px_per_mm=seg.px_per_mm, roi=seg.roi,
                     mask_px=int(cv2.countNonZero(seg.mask)), pose=tuple(pose), z=z,
                     segmentation=seg if keep_arrays else None, dark=dark if keep_arrays else None,
                     labels=labels, registration=None if reg is None else {**reg.to_dict()},
                     gaps=gaps, holes=len(defects), normal_look=look_stats, gap_labels=gap_labels,
                     underextrusion=under)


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
def _auto_dark(look: np.ndarray, seg: Segmentation, s: DetectSettings, pits=None):
    """Dark pixels relative to the layer's local normal look; returns (dark mask, ratio, gray,
    core mask or None: with hysteresis, a piece of `dark` counts only if it holds a core pixel).
    `pits`: (the look before the glint opening, the opening's kernel px): see _fill_pits."""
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
    if pits is not None:     # a glint that a dark wall encloses is a pit's floor
        r8 = _fill_pits(r8, look, pits[0], pits[1], q50, seg.mask, s)
    if s.open_mm > 0:
        # Grey closing fills dark structures thinner than open_mm (the valleys between lines,
        # specks). Thresholding commutes with it: {closed < t} is the opening of {r < t}, so
        # both the texture statistics and the defect mask below see the same blob-like darks.
        k_o = open_px(s.open_mm, seg.px_per_mm)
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
            joins = weak             # before the reach: what joins pieces of one hole (join_pieces)
        core = dark                  # pieces of the result without a core pixel are dropped in _select
    # one gap seen in pieces (lines of the layer below cross it) is one defect: the closing
    k_c = odd_px(s.close_mm, seg.px_per_mm) if s.close_mm > 0 else 0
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


def _fill_pits(r8: np.ndarray, look: np.ndarray, look0: np.ndarray, k_g: int, q50: float, mask: np.ndarray,
               s: DetectSettings) -> np.ndarray:
    """A glint that a dark wall encloses is the floor of a pit: it takes the wall's level.

    A pit in a glossy layer shows a glint on its floor inside a shadowed wall (a dark ring or
    crescent). The glint opening gives the glint the brightest level that fits around it, so
    the pit becomes a thin dark ring around a mid-grey floor, which the valley closing then
    takes for a line valley: the glint hides the pit. The diffuse light on a pit's floor is
    no more than on its wall (the floor sees less of the light around it), and the glint is
    specular, not the floor's own look. So where at least `pit_enclosed` of a glint's
    surroundings (a band glint_mm / 2 wide around it, on the layer) is dark, at least
    `ring_contrast` below the normal look (what a defect must be against its ring), and less
    than 1 - `pit_enclosed` of the next band beyond is (a rim: a pit is a hole in the layer,
    the layer lies beyond its wall), the glint and its band take the darkest level within
    glint_mm: the pit is one dark blob, judged by every test as any other, and, as every
    candidate, set aside from the layer's clean texture (the cut-off is measured without it:
    a pit's thin wall is no clean texture). Left as the opening made them: a glint on the
    layer or beside one valley (not enclosed), a glint amid a dark zone (no rim: that zone's
    texture), and a streak (PIT_STREAK times longer than wide: a line's ridge or wall reflects
    the light as a streak along it, a pit's bowl as a spot).
    `r8`: the ratio to the normal look (128 = 1); `look`: the glint-opened look; `look0`: before."""
    # glints as join_pieces has them: brighter than the opening by GLINT_RATIO of (level + noise)
    lim = cv2.convertScaleAbs(look, alpha=GLINT_RATIO, beta=GLINT_RATIO * NOISE_FLOOR)
    glint = cv2.compare(cv2.subtract(look0, look), lim, cv2.CMP_GT)
    cv2.bitwise_and(glint, mask, dst=glint)
    r = max(2, k_g // 2)
    k = (2 * r + 1, 2 * r + 1)
    X0, Y0, X1, Y1 = _box(glint, 2 * r)
    if X1 <= X0:
        return r8
    _, dk = cv2.threshold(r8[Y0:Y1, X0:X1], q50 * (1 - (s.ring_contrast or s.auto_contrast)) * 128.0, 255,
                          cv2.THRESH_BINARY_INV)
    cv2.bitwise_and(dk, mask[Y0:Y1, X0:X1], dst=dk)
    g = cv2.bitwise_and(glint[Y0:Y1, X0:X1], cv2.dilate(dk, np.ones(k, np.uint8)))   # a dark wall near
    if not cv2.countNonZero(g):
        return r8
    n, lab = cv2.connectedComponents(g, connectivity=8, ltype=cv2.CV_32S)
    pts = cv2.findNonZero(g).reshape(-1, 2)
    xs, ys = pts[:, 0], pts[:, 1]
    lg = lab[ys, xs]
    # How much of each glint's surroundings is dark: its wall (within r of its pixels) and what
    # lies beyond (r to 2r), on the layer; the dark and the layer pixels around each glint
    # pixel, summed over the glint.
    ng = cv2.compare(g, 0, cv2.CMP_EQ)
    dm = [cv2.bitwise_and(m, ng) for m in (dk, mask[Y0:Y1, X0:X1])]
    wall = [np.bincount(lg, cv2.boxFilter(m, cv2.CV_32F, k, normalize=False)[ys, xs], n) for m in dm]
    beyond = [np.bincount(lg, cv2.boxFilter(m, cv2.CV_32F, (4 * r + 1, 4 * r + 1), normalize=False)[ys, xs], n) - w
              for m, w in zip(dm, wall)]
    # a rim: mostly dark around the glint, mostly layer beyond it (a glint amid a dark zone is
    # that zone's texture, not the floor of a pit)
    enc = (wall[0] >= s.pit_enclosed * np.maximum(wall[1], 1.0)) & \
        (beyond[0] < (1 - s.pit_enclosed) * np.maximum(beyond[1], 1.0))
    enc[0] = False
    sel = enc[lg]
    if not np.any(sel):
        return r8
    # the enclosed glints' shape (second moments of their pixels): a spot, not a streak
    xs, ys, lg = xs[sel], ys[sel], lg[sel]
    cnt = np.maximum(np.bincount(lg, minlength=n), 1)
    dx, dy = xs - (np.bincount(lg, xs, n) / cnt)[lg], ys - (np.bincount(lg, ys, n) / cnt)[lg]
    sxx, syy, sxy = (np.bincount(lg, v, n) / cnt for v in (dx * dx, dy * dy, dx * dy))
    sxx, syy = sxx + 1 / 12, syy + 1 / 12                 # a pixel is a square, not a point
    half, det = (sxx + syy) / 2, sxx * syy - sxy * sxy
    disc = np.sqrt(np.maximum(half * half - det, 0.0))
    enc &= half + disc <= PIT_STREAK ** 2 * (half - disc)  # (length / width)^2 = eigenvalue ratio
    sel = enc[lg]
    if not np.any(sel):
        return r8
    keep = np.zeros_like(g)
    keep[ys[sel], xs[sel]] = 255
    fill = cv2.dilate(keep, np.ones(k, np.uint8))        # the pit's floor: the glint and its band
    out = r8.copy()
    crop = out[Y0:Y1, X0:X1]
    cv2.copyTo(cv2.erode(crop, np.ones((k_g, k_g), np.uint8)), fill, crop)   # the erosion is never brighter
    return out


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
