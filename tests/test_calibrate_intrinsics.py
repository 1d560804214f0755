"""Intrinsics from rendered board views of a known camera; bad image sets refused with a reason."""
from __future__ import annotations

import numpy as np
import pytest

import calibrate_synth as S
from clp_klipper.errors import CalibrationError
from clp_klipper.vision import calibrate as cal


@pytest.fixture(scope="module")
def views():
    return S.board_views(12, seed=3)


def _rel(res):
    K = res.camera_matrix
    return np.abs(np.array([K[0, 0] / S.K_TRUE[0, 0], K[1, 1] / S.K_TRUE[1, 1],
                            K[0, 2] / S.K_TRUE[0, 2], K[1, 2] / S.K_TRUE[1, 2]]) - 1)


def test_checkerboard_views_recover_the_camera_within_one_percent(views):
    res = cal.calibrate_intrinsics(views, S.BOARD)
    assert _rel(res).max() < 0.01, _rel(res)
    assert res.rms_px < 0.2
    assert len(res.used) == 12 and all(v.error_px < 0.3 for v in res.used)
    # the distortion is recovered too: undistorting with it straightens what the true lens bent
    edge = np.array([[20.0, 20.0], [1260.0, 700.0], [640.0, 20.0]])
    import cv2
    a = cv2.undistortPoints(edge.reshape(-1, 1, 2), S.K_TRUE, S.DIST_TRUE).reshape(-1, 2)
    b = cv2.undistortPoints(edge.reshape(-1, 1, 2), res.camera_matrix, res.dist_coeffs).reshape(-1, 2)
    assert np.abs((a - b) * 660).max() < 1.0
    s = res.summary()
    assert s["views_used"] == 12 and len(s["per_view"]) == 12 and s["coverage"] >= 0.25


def test_charuco_views_recover_the_camera_within_one_percent():
    spec = cal.BoardSpec("charuco", 10, 7, 6.0, 4.5)
    res = cal.calibrate_intrinsics(S.board_views(12, seed=5, spec=spec), spec)
    assert _rel(res).max() < 0.01, _rel(res)


def test_too_few_views_are_refused(views):
    with pytest.raises(CalibrationError, match=r"found in 6 of 6 images, 10 needed"):
        cal.calibrate_intrinsics(views[:6], S.BOARD)


def test_blank_and_unreadable_images_are_named_in_the_refusal(views):
    blank = [(f"blank{k}.png", np.full((720, 1280, 3), 40, np.uint8)) for k in range(4)]
    with pytest.raises(CalibrationError, match=r"found in 8 of 13 images.*blank0.png.*gone.png"):
        cal.calibrate_intrinsics(views[:8] + blank + [("gone.png", None)], S.BOARD)


def test_images_of_different_sizes_are_refused(views):
    small = [("small.png", np.zeros((480, 640, 3), np.uint8))]
    with pytest.raises(CalibrationError, match="differ in size"):
        cal.calibrate_intrinsics(views + small, S.BOARD)


def test_views_from_two_different_cameras_are_refused():
    """Inconsistent views (half from another lens) cannot be fitted by one camera."""
    other = S.true_camera()
    other.camera_matrix = np.array([[700.0, 0, 560.0], [0, 700.0, 420.0], [0, 0, 1]])
    other.dist_coeffs = np.array([0.25, -0.1, 0, 0, 0])
    mixed = S.board_views(6, seed=7) + S.board_views(6, seed=8, model=other, distance=110.0)
    with pytest.raises(CalibrationError, match=r"views are inconsistent: .* leaves 0.\d\d px RMS while the corners are located to 0.\d\d px"):
        cal.calibrate_intrinsics(mixed, S.BOARD)


def test_views_crowded_in_the_middle_are_refused():
    """A small board kept in the middle of the image: the edges, where distortion lives, are never seen."""
    model = S.true_camera()
    small = cal.BoardSpec("checker", 6, 5, 4.0)
    rng = np.random.default_rng(11)
    imgs = []
    for k in range(10):
        R = __import__("cv2").Rodrigues(np.radians([rng.uniform(-35, 35), rng.uniform(-35, 35), rng.uniform(-20, 20)]))[0]
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = np.array([0.0, 0.0, 130.0]) - R @ np.array([12.0, 10.0, 0.0])
        imgs.append((f"c{k}.png", cal.render_board_view(model, small, T, seed=k)))
    with pytest.raises(CalibrationError, match=r"cover \d+% of the image, 25% needed"):
        cal.calibrate_intrinsics(imgs, small)


def test_rms_above_the_bound_is_refused(views):
    with pytest.raises(CalibrationError, match=r"RMS reprojection error 0.\d\d px is above the bound 0.01 px"):
        cal.calibrate_intrinsics(views, S.BOARD, max_rms=0.01)


def test_flat_on_views_are_refused_as_poorly_determined():
    """Boards always square-on to the camera: focal length and distance cannot be told apart."""
    model = S.true_camera()
    imgs = []
    bw, bh = S.BOARD.size_mm
    for k, (u, v) in enumerate([(-40, -20), (0, -20), (40, -20), (-40, 20), (0, 20), (40, 20), (-20, 0), (20, 0), (0, 0), (-40, 0)]):
        T = np.eye(4)
        T[:3, 3] = [u - bw / 2, v - bh / 2, 120.0]
        imgs.append((f"flat{k}.png", cal.render_board_view(model, S.BOARD, T, seed=k)))
    with pytest.raises(CalibrationError, match="same angle in every view.*tilt the board"):
        cal.calibrate_intrinsics(imgs, S.BOARD)
