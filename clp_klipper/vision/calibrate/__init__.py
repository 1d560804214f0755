"""Calibration of the head camera: the board, intrinsics, the printed target and T_CN, the check.

Pure functions: they take images and numbers and return numbers and images; the
`clp calibrate` command (commands/calibrate.py) does the file I/O. The target's G-code
is written by `gcode.target`.

Frames as in camera.py: B bed (G-code frame), N nozzle (bed axes, origin at the tip),
C camera (OpenCV). With the nozzle at n, T_NB = translation by -n and
T_CB = T_CN . T_NB. A point p of the printed target (bed frame) is therefore the point
p - n of the nozzle frame, so every view adds fixed, known points of the nozzle frame:
all views together are one PnP problem for T_CN.

Rooms:
    board.py       the ChArUco board's spec and image
    paper.py       the board as PNG (with its DPI) and a true-scale PDF page
    intrinsics.py  corners, coverage and OpenCV's calibration, with the refusals
    target.py      the printed target's spec (TargetSpec)
    poses.py       capture poses and the poses document
    blobs.py       finding the target's squares in a photo
    pnp.py         solving T_CN from all views (centroid bias, joint refinement, residuals)
    check.py       the check overlay
    synth.py       synthetic views for tests, benchmarks and demos
"""
from __future__ import annotations

from .blobs import TargetDetection, find_target  # noqa: F401
from .board import DICTIONARIES, BoardSpec, board_dpi_square, board_image  # noqa: F401
from .check import check_target, overlay  # noqa: F401
from .intrinsics import BoardView, IntrinsicsResult, calibrate_intrinsics, corner_noise_px, find_board  # noqa: F401
from .paper import PAGES_MM, page_size, pdf_bytes, png_bytes  # noqa: F401
from .pnp import ExtrinsicsResult, ExtrinsicsView, centroid_bias, solve_extrinsics  # noqa: F401
from .poses import capture_poses, load_poses_document, poses_document  # noqa: F401
from .synth import render_board_view, render_plane, render_target_view, target_texture  # noqa: F401
from .target import TargetSpec  # noqa: F401
