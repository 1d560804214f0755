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
