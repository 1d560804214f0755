"""The printed target for T_CN: a grid of squares on the bed, one square larger to fix its orientation."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ...errors import CalibrationError


@dataclass(frozen=True)
class TargetSpec:
    """A grid of `cols` x `rows` filled squares printed on the bed, one or two layers.

    Feature (i, j) sits at origin + (i*pitch, j*pitch), z = z_top; the square at
    grid index `marker` is `marker_scale` x larger, which (with the fact the
    camera sees the bed from above) makes the grid's orientation unambiguous.
    """

    cols: int = 5
    rows: int = 4
    pitch_mm: float = 6.0
    square_mm: float = 3.0
    origin: tuple[float, float] = (0.0, 0.0)   # bed XY of feature (0, 0)
    layers: int = 2
    layer_height: float = 0.2
    nozzle: float = 0.4
    marker: tuple[int, int] = (1, 0)
    marker_scale: float = 1.6

    def __post_init__(self):
        if self.cols < 3 or self.rows < 3:
            raise CalibrationError("the target needs at least 3x3 squares")
        if self.square_mm < 4 * self.nozzle:
            raise CalibrationError(f"squares of {self.square_mm} mm are too small for a {self.nozzle} mm nozzle (>= 4 line widths)")
        if self.pitch_mm - self.square_mm * (1 + self.marker_scale) / 2 < 2 * self.nozzle:
            raise CalibrationError("pitch too small: the marker square would touch its neighbours")
        mi, mj = self.marker
        if not (1 <= mi <= self.cols - 2 and mj in (0, self.rows - 1)):
            raise CalibrationError("the marker square must be on the first or last row, not in a corner")
        if not (1 <= self.layers <= 5 and 0.05 <= self.layer_height <= 0.8 * self.nozzle + 1e-9):
            raise CalibrationError("layers must be 1..5 and the layer height at most 0.8 x the nozzle")

    @classmethod
    def for_nozzle(cls, nozzle: float = 0.4, center: tuple[float, float] = (125.0, 105.0), **kw) -> "TargetSpec":
        """Squares of ~7.5 line widths (3 mm for a 0.4 mm nozzle), twice that apart."""
        square = round(max(3.0, 7.5 * nozzle), 2)
        pitch = round(2 * square, 2)
        cols, rows = kw.pop("cols", 5), kw.pop("rows", 4)
        origin = (center[0] - (cols - 1) * pitch / 2, center[1] - (rows - 1) * pitch / 2)
        kw.setdefault("layer_height", round(min(0.2, 0.6 * nozzle), 3))
        return cls(cols=cols, rows=rows, pitch_mm=pitch, square_mm=square, origin=origin, nozzle=nozzle, **kw)

    @property
    def z_top(self) -> float:
        return self.layers * self.layer_height

    @property
    def count(self) -> int:
        return self.cols * self.rows

    def grid(self) -> np.ndarray:
        """Grid indices (i, j) in feature order (row-major from (0, 0))."""
        return np.array([(i, j) for j in range(self.rows) for i in range(self.cols)], dtype=int)

    def features(self) -> np.ndarray:
        """Square centres (N, 3), bed frame, on the target's top surface."""
        g = self.grid().astype(float)
        xy = np.asarray(self.origin, float) + g * self.pitch_mm
        return np.column_stack([xy, np.full(len(xy), self.z_top)])

    def half_sizes(self) -> np.ndarray:
        hs = np.full(self.count, self.square_mm / 2)
        hs[self.index(*self.marker)] *= self.marker_scale
        return hs

    def index(self, i: int, j: int) -> int:
        return j * self.cols + i

    def outlines(self, per_edge: int = 8) -> list[np.ndarray]:
        """Each square's outline (per_edge*4, 3) in the bed frame (densely sampled: distortion bends edges)."""
        t = np.linspace(0, 1, per_edge, endpoint=False)
        unit = np.concatenate([np.column_stack([-1 + 2 * t, -np.ones_like(t)]), np.column_stack([np.ones_like(t), -1 + 2 * t]),
                               np.column_stack([1 - 2 * t, np.ones_like(t)]), np.column_stack([-np.ones_like(t), 1 - 2 * t])])
        out = []
        for c, hs in zip(self.features(), self.half_sizes()):
            xy = c[:2] + unit * hs
            out.append(np.column_stack([xy, np.full(len(xy), c[2])]))
        return out

    def bbox(self) -> tuple[float, float, float, float]:
        f, m = self.features(), float(self.half_sizes().max())
        return float(f[:, 0].min() - m), float(f[:, 1].min() - m), float(f[:, 0].max() + m), float(f[:, 1].max() + m)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["origin"], d["marker"] = list(self.origin), list(self.marker)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TargetSpec":
        try:
            kw = {k: d[k] for k in ("cols", "rows", "pitch_mm", "square_mm", "layers", "layer_height", "nozzle", "marker_scale")}
            kw["origin"] = tuple(float(v) for v in d["origin"])
            kw["marker"] = tuple(int(v) for v in d["marker"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"target description incomplete or malformed ({exc})") from None
        return cls(**kw)
