"""A layer under-extruded everywhere: grooves along its lines, measured where the G-code put them.

Lines narrower than the G-code asks leave a groove between neighbours in which the layer below
shows, shadowed by the lines beside it (under diffuse light a groove floor h/2 wide gets ~0.35
of an open floor's light). Per blob the detector sees such a layer as an even texture at a lower
level (docs/vision.md), so this is a layer-level test. With the layer's own moves
(`coverage`) the look is sampled across each line, centred on it, over one line spacing (the
slicer's: width - h (1 - pi/4), from E): mid-groove to mid-groove. The profiles are folded per
2 mm tile of the bed (the per-bin median over the tile's lines: glints and specks do not count),
and a tile's groove depth is (brightest - darkest bin) / (brightest + NOISE_FLOOR): how much
darker the grooves read than the line tops. Filament, exposure and light level divide out (the
same albedo on both); the NOISE_FLOOR (32 gray, as in the texture test) keeps a dark layer's
additive part (the tops' specular sheen, the sensor's offset: on black filament it is most of
the tops' level) from reading as deep grooves. The circular profile's min and max need no
phase, so a registration error under half a spacing does not matter. A layer whose median
tile reaches `groove_depth` is under-extruded; its grooves are leak paths along the lines,
weighed as gaps are: ceil(length / gap_unit_mm) of the lines in its grooved tiles.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .candidates import NOISE_FLOOR

NB = 16               # profile bins over one line spacing
STEP_MM = 0.25        # a profile every this along each line
MAX_PROFILES = 20000  # more on a large layer: a regular lattice of its tiles is judged (the cost stays bounded)
TILE_MM = 2.0         # profiles are folded per tile of the bed this wide
TILE_MIN = 20         # a tile is judged on at least this many profiles
MIN_TILES = 3         # a layer is judged on at least this many tiles
MIN_SPACING_PX = 4.0  # a line spacing under this many pixels is not resolved: no measure


@dataclass
class Grooves:
    """The layer-level under-extrusion finding (Detection.underextrusion)."""

    depth: float            # median tile's groove depth: (line top - groove) / (line top + NOISE_FLOOR)
    cutoff: float           # groove_depth
    flagged: bool
    tiles: int              # tiles judged
    grooved_tiles: int      # tiles at or over the cut-off
    length_mm: float        # line length in the grooved tiles (the leak path's length)
    weight: int             # what it adds to the tally (flagged: ceil(length / gap_unit_mm))
    width_mm: float         # the line width the G-code asks for (median over the lines judged)
    spacing_mm: float       # the line spacing that goes with it
    x_mm: float             # centre of the grooved tiles (bed, on the layer plane; all tiles if none)
    y_mm: float

    def as_defect(self) -> dict:
        """The controller's defect entry: one layer-wide finding, weighed by the grooves' length as
        gaps are (control/correction.py irons the whole layer for it)."""
        return {"x_mm": round(self.x_mm, 3), "y_mm": round(self.y_mm, 3), "area_mm2": None, "kind": "underextrusion",
                "weight": self.weight, "depth": round(self.depth, 3), "length_mm": round(self.length_mm, 1),
                "width_mm": round(self.width_mm, 3)}

    def to_dict(self) -> dict:
        return {"depth": round(self.depth, 3), "cutoff": self.cutoff, "flagged": self.flagged, "tiles": self.tiles,
                "grooved_tiles": self.grooved_tiles, "length_mm": round(self.length_mm, 1), "weight": self.weight,
                "width_mm": round(self.width_mm, 3), "spacing_mm": round(self.spacing_mm, 3),
                "x_mm": round(self.x_mm, 3), "y_mm": round(self.y_mm, 3)}


def groove_depth(look: np.ndarray, seg, coverage, camera, pose, z: float, s, *, layer_height: float = 0.2,
                 filament_diameter: float = 1.75, warp: np.ndarray | None = None) -> Grooves | None:
    """The finding for the layer whose blurred look (ROI, uint8, before the glint opening: the
    opening erases lines narrower than glint_mm) is `look`, or None where it cannot be measured
    (no lines, a spacing under MIN_SPACING_PX, fewer than MIN_TILES tiles on the mask)."""
    from .render import Strokes

    st = Strokes.of(coverage).extruding()
    if len(st) == 0:
        return None
    L = np.hypot(st.x1 - st.x0, st.y1 - st.y0)
    w = st.widths(layer_height, filament_diameter, s.nozzle_mm)
    sp = w - layer_height * (1 - math.pi / 4)
    if float(np.median(sp)) * seg.px_per_mm < MIN_SPACING_PX:
        return None
    # profile centres every STEP_MM along each line (at least its middle), across its normal
    n = np.maximum(1, np.floor(L / STEP_MM).astype(int))
    k = np.repeat(np.arange(len(st)), n)
    j = np.arange(len(k)) - np.repeat(np.cumsum(n) - n, n)
    t = (j + 0.5) / n[k]
    dx, dy = (st.x1 - st.x0)[k], (st.y1 - st.y0)[k]
    cx, cy = st.x0[k] + t * dx, st.y0[k] + t * dy
    ux, uy = -dy / L[k], dx / L[k]
    # Projected per tile: its centre and 1 mm along x and y give the camera's local affine map
    # (its curvature over a tile is far below a pixel); each profile runs from its line's centre
    # half a spacing either way.
    tx, ty = np.floor(cx / TILE_MM), np.floor(cy / TILE_MM)
    m = 1
    if len(k) > MAX_PROFILES:
        # a large layer: every m-th tile on a diagonal lattice, spread over all of it, each
        # still sampled every STEP_MM (a tile needs TILE_MIN profiles)
        m = int(math.ceil(len(k) / MAX_PROFILES))
        keep = ((tx + 3 * ty) % m) == 0
        k, cx, cy, ux, uy, tx, ty = k[keep], cx[keep], cy[keep], ux[keep], uy[keep], tx[keep], ty[keep]
    key = tx.astype(np.int64) * 1_000_003 + ty.astype(np.int64)
    keys, inv = np.unique(key, return_inverse=True)
    inv = inv.ravel()
    first = np.zeros(len(keys), np.int64)
    first[inv[::-1]] = np.arange(len(inv))[::-1]
    ox, oy = (tx[first] + 0.5) * TILE_MM, (ty[first] + 0.5) * TILE_MM
    q = _roi_px(camera.project_xy(np.column_stack([np.concatenate([ox, ox + 1, ox]), np.concatenate([oy, oy, oy + 1])]),
                                  z, pose), seg, warp).astype(np.float64).reshape(3, -1, 2)
    p0, jx, jy = q[0][inv], (q[1] - q[0])[inv], (q[2] - q[0])[inv]
    rx, ry = cx - ox[inv], cy - oy[inv]
    c = p0 + jx * rx[:, None] + jy * ry[:, None]
    on = _sample(seg.mask, c[:, 0].astype(np.float32), c[:, 1].astype(np.float32), cv2.INTER_NEAREST) > 0
    if int(on.sum()) < MIN_TILES * TILE_MIN:
        return None
    k, cx, cy, c, inv, jx, jy, ux, uy = k[on], cx[on], cy[on], c[on], inv[on], jx[on], jy[on], ux[on], uy[on]
    half = 0.5 * sp[k]
    d = jx * (half * ux)[:, None] + jy * (half * uy)[:, None]        # centre to the profile's end, px
    o = ((np.arange(NB) + 0.5) / NB - 0.5) * 2.0                     # mid-groove to mid-groove, in half spacings
    mx = (c[:, 0:1] + o[None, :] * d[:, 0:1]).astype(np.float32)
    my = (c[:, 1:2] + o[None, :] * d[:, 1:2]).astype(np.float32)
    ok = np.all(_sample(seg.mask, mx, my, cv2.INTER_NEAREST) > 0, axis=1)   # the whole profile on the layer
    if int(ok.sum()) < MIN_TILES * TILE_MIN:
        return None
    v = _sample(look, mx[ok], my[ok], cv2.INTER_LINEAR).astype(np.float32)
    inv = inv[ok]
    cx, cy, lk = cx[ok], cy[ok], k[ok]
    cnt = np.bincount(inv, minlength=len(keys))
    good = cnt >= TILE_MIN
    if int(good.sum()) < MIN_TILES:
        return None
    # per tile and bin: the median over the tile's profiles (one sort: the tile's index lifts
    # each tile's values above the previous tile's, every column sorted on its own)
    mid = np.cumsum(cnt) - cnt + cnt // 2
    mid = mid[good]
    lift = inv.astype(np.float64) * 512.0
    srt = np.sort(v + lift[:, None], axis=0)
    prof = srt[mid] - np.sort(lift)[mid][:, None]
    top = prof.max(axis=1)
    depth = (top - prof.min(axis=1)) / (top + NOISE_FLOOR)
    med = float(np.median(depth))
    cut = float(s.groove_depth)
    grooved = depth >= cut
    tiles = np.nonzero(good)[0]
    sel = np.isin(inv, tiles[grooved])
    # each profile stands for L / n of its line; on a lattice of every m-th tile, for m times that
    length = m * float(np.sum(L[lk[sel]] / n[lk[sel]]))
    flagged = med >= cut
    where = sel if sel.any() else np.isin(inv, tiles)
    weight = int(math.ceil(length / s.gap_unit_mm)) if flagged else 0
    return Grooves(med, cut, bool(flagged), int(len(tiles)), int(grooved.sum()), length, weight,
                   float(np.median(w[lk])), float(np.median(sp[lk])), float(cx[where].mean()), float(cy[where].mean()))


def _sample(img: np.ndarray, x: np.ndarray, y: np.ndarray, interp: int) -> np.ndarray:
    """img at the points (x, y) (any shape): cv2.remap, whose maps must stay under 32767 rows."""
    shape = x.shape
    xf, yf = x.ravel(), y.ravel()
    W = 4096
    pad = (-len(xf)) % W
    xf, yf = np.concatenate([xf, np.full(pad, -1, np.float32)]), np.concatenate([yf, np.full(pad, -1, np.float32)])
    out = cv2.remap(img, xf.reshape(-1, W), yf.reshape(-1, W), interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.ravel()[:len(x.ravel())].reshape(shape)


def _roi_px(px: np.ndarray, seg, warp: np.ndarray | None) -> np.ndarray:
    """Full-frame pixels (the registration's warp applied) to the segmentation's ROI, float32."""
    if warp is not None:
        px = px @ warp[:, :2].T + warp[:, 2]
    return (px - seg.offset).astype(np.float32)


# ---- a photo's own lines (no G-code) -------------------------------------------------------
PITCH_MM = (0.3, 0.7)     # line spacings looked for: 0.25-0.6 mm nozzles
PEAK_MIN = 8.0            # the strongest period stands at least this far (and twice noise's largest) over its ring's median
FFT_PX_PER_MM = 16.0      # the spectrum is taken on the photo shrunk to at most this scale


@dataclass
class PhotoLines:
    """Parallel lines read off a photo's spectrum: where no G-code says where the lines run."""

    strokes: object          # render.Strokes in the photo's bed frame (vision/photo.py), width = the spacing's
    pitch_mm: float
    angle_deg: float         # the lines' direction in the bed frame (0..180, counter-clockwise from +x)
    peak: float              # the period's power over the band's median

    def to_dict(self) -> dict:
        return {"pitch_mm": round(self.pitch_mm, 3), "angle_deg": round(self.angle_deg, 1), "peak": round(self.peak, 1)}


def photo_lines(image: np.ndarray, mask: np.ndarray, px_per_mm: float, layer_height: float = 0.2) -> PhotoLines | None:
    """The lines of a photo judged without G-code (`clp detect --region`), for the groove test:
    the strongest period in PITCH_MM of the layer's high-passed look (a Hann-windowed spectrum of
    the region `mask`, full frame), as parallel strokes over the region. None where no period
    stands out (PEAK_MIN): lines that curve (perimeters), a layer too fine for the scale, no
    lines at all; the groove test then has nothing to measure. Photo frame only: x = (u - cx) / s,
    y = -(v - cy) / s."""
    from .render import Strokes

    ys, xs = np.nonzero(mask)
    if len(xs) < 400 or px_per_mm * PITCH_MM[0] < MIN_SPACING_PX:
        return None
    x0, x1, y0, y1 = int(xs.min()), int(xs.max()) + 1, int(ys.min()), int(ys.max()) + 1
    g = image[y0:y1, x0:x1]
    g = cv2.cvtColor(g, cv2.COLOR_BGR2GRAY) if g.ndim == 3 else g
    m = mask[y0:y1, x0:x1]
    f = min(1.0, FFT_PX_PER_MM / px_per_mm)
    if f < 1.0:
        g = cv2.resize(g, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
        m = cv2.resize(m, (g.shape[1], g.shape[0]), interpolation=cv2.INTER_NEAREST)
    s = px_per_mm * f
    a = g.astype(np.float32)
    a -= cv2.GaussianBlur(a, (0, 0), 1.0 * s)              # the lines, without the light's slow change
    a *= (m > 0).astype(np.float32)
    H, W = a.shape
    a *= np.outer(np.hanning(H), np.hanning(W)).astype(np.float32)
    F = np.abs(np.fft.fftshift(np.fft.fft2(a))) ** 2
    fy = (np.arange(H) - H // 2) / H * s
    fx = (np.arange(W) - W // 2) / W * s
    FX, FY = np.meshgrid(fx, fy)
    R = np.hypot(FX, FY)
    band = (R >= 1.0 / PITCH_MM[1]) & (R <= 1.0 / PITCH_MM[0])
    if int(band.sum()) < 20:
        return None
    # Each frequency against the median power of its own ring (the same spatial frequency in
    # every direction): noise, grain and glints are about as strong in every direction, lines in
    # one. So a peak is a direction that stands out, whatever the texture's overall spectrum.
    ring = np.round(np.hypot((np.arange(W) - W // 2)[None, :] / W, (np.arange(H) - H // 2)[:, None] / H) * max(H, W)).astype(np.int64)
    rb = ring[band]
    order_ = np.argsort(rb, kind="stable")
    rs, vs = rb[order_], F[band][order_]
    starts = np.flatnonzero(np.r_[True, rs[1:] != rs[:-1]])
    ends = np.r_[starts[1:], len(rs)]
    med = np.empty(len(starts))
    for j, (a0, a1) in enumerate(zip(starts, ends)):
        med[j] = float(np.median(vs[a0:a1]))
    ratio = vs / np.maximum(np.repeat(med, ends - starts), 1e-9)
    best = int(np.argmax(ratio))
    peak = float(ratio[best])
    # the largest of n noise ratios (exponential powers over their median) is ~log2(n): twice
    # that is a direction that stands out
    if peak < max(PEAK_MIN, 2.0 * math.log2(len(ratio))):
        return None
    i = int(np.flatnonzero(band)[order_[best]])
    kx, ky = float(FX.flat[i]), float(FY.flat[i])
    p = 1.0 / math.hypot(kx, ky)
    nx, ny = kx * p, -ky * p                    # across the lines, in the bed frame (image y down)
    dx, dy = -ny, nx                            # along them
    h, w = mask.shape
    cx, cy = ((x0 + x1) / 2 - w / 2) / px_per_mm, -((y0 + y1) / 2 - h / 2) / px_per_mm
    r = math.hypot(x1 - x0, y1 - y0) / 2 / px_per_mm
    offs = np.arange(-r, r + p, p)
    ox, oy = cx + offs * nx, cy + offs * ny
    n = len(offs)
    width = p + layer_height * (1 - math.pi / 4)
    st = Strokes(ox - r * dx, oy - r * dy, ox + r * dx, oy + r * dy, np.ones(n), width=np.full(n, width))
    return PhotoLines(st, p, math.degrees(math.atan2(dy, dx)) % 180.0, peak)
