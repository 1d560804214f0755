"""The intrinsics board: a ChArUco board's spec and its image."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ...errors import CalibrationError


DICTIONARIES = {"4x4_50": cv2.aruco.DICT_4X4_50, "4x4_100": cv2.aruco.DICT_4X4_100,
                "5x5_100": cv2.aruco.DICT_5X5_100, "6x6_250": cv2.aruco.DICT_6X6_250}


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board: `cols` x `rows` squares of `square_mm`.

    checker: the inner corners ((cols-1) x (rows-1)) are the features; the
    whole board must be in view. charuco: ArUco markers in the white squares
    name every corner, so a partly visible board still counts (better close up).
    """

    kind: str = "checker"          # "checker" | "charuco"
    cols: int = 10
    rows: int = 7
    square_mm: float = 6.0
    marker_mm: float = 4.5         # charuco only
    dictionary: str = "4x4_50"     # charuco only

    def __post_init__(self):
        if self.kind not in ("checker", "charuco"):
            raise CalibrationError(f"board type {self.kind!r} unknown: use checker or charuco")
        if self.cols < 3 or self.rows < 3 or self.cols > 40 or self.rows > 40:
            raise CalibrationError(f"board needs 3..40 squares each way, got {self.cols}x{self.rows}")
        if not 0.5 <= self.square_mm <= 200:
            raise CalibrationError(f"square size {self.square_mm} mm out of range (0.5..200)")
        if self.kind == "charuco":
            if not 0 < self.marker_mm < self.square_mm:
                raise CalibrationError("charuco marker size must be smaller than the square size")
            if self.dictionary not in DICTIONARIES:
                raise CalibrationError(f"dictionary {self.dictionary!r} unknown: use one of {', '.join(DICTIONARIES)}")
            if self.cols * self.rows // 2 > cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary]).bytesList.shape[0]:
                raise CalibrationError(f"dictionary {self.dictionary} has too few markers for {self.cols}x{self.rows} squares")

    @property
    def inner(self) -> tuple[int, int]:
        return self.cols - 1, self.rows - 1

    @property
    def size_mm(self) -> tuple[float, float]:
        return self.cols * self.square_mm, self.rows * self.square_mm

    def charuco(self):
        d = cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary])
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_mm, self.marker_mm, d)

    def corner_points(self) -> np.ndarray:
        """Inner corners in board mm (z = 0), in the order the detector returns them."""
        if self.kind == "charuco":
            return np.asarray(self.charuco().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
        c, r = self.inner
        g = np.mgrid[0:c, 0:r].T.reshape(-1, 2) + 1.0
        return np.column_stack([g * self.square_mm, np.zeros(len(g))])


def board_image(spec: BoardSpec, px_per_square: int) -> np.ndarray:
    """The board as a grayscale image (0 black, 255 white), with a white quiet zone of one square."""
    s = int(px_per_square)
    if s < 8:
        raise CalibrationError("board rendering needs at least 8 px per square (raise --dpi)")
    w, h = spec.cols * s, spec.rows * s
    if spec.kind == "charuco":
        img = spec.charuco().generateImage((w, h), marginSize=0, borderBits=1)
    else:
        yy, xx = np.mgrid[0:spec.rows, 0:spec.cols]
        cells = np.where((xx + yy) % 2 == 0, 0, 255).astype(np.uint8)
        img = np.kron(cells, np.ones((s, s), dtype=np.uint8))
    return cv2.copyMakeBorder(img, s, s, s, s, cv2.BORDER_CONSTANT, value=255)


def board_dpi_square(square_mm: float, dpi: float) -> tuple[int, float]:
    """Pixels per square at about `dpi`, and the exact DPI that makes the square true to size."""
    px = max(8, int(round(square_mm / 25.4 * dpi)))
    return px, px * 25.4 / square_mm
