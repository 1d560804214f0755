"""The webcam image of a layer (report/snapshot.py): a frame rendered by the simulator's camera
(our own model of a head-camera photo), its outline in green, the defects circled and numbered
in red at their projected places, the corner text, cropped and scaled to a small JPEG."""
from __future__ import annotations

import cv2
import numpy as np

from clp_klipper.report.snapshot import layer_snapshot, verdict_of
from clp_klipper.vision.camera import CameraModel
from clp_klipper.vision.pose import capture_pose
from clp_klipper.vision.render import DefectSpec, render_layer, synthetic_layer

CAM = CameraModel.example()
Z = 5.0
SHAPE = [((100, 90, 124, 110), [(108, 96, 116, 104)], "a")]


def _decode(b: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return img


def test_outline_defects_and_corner():
    loops, strokes = synthetic_layer(SHAPE)
    pose = capture_pose((100, 90, 124, 110), Z, CAM)
    frame, truth = render_layer(CAM, pose, Z, strokes, defects=[DefectSpec(104.0, 100.0, 2.0)], seed=1)
    defects = [{"x_mm": t["x_mm"], "y_mm": t["y_mm"], "area_mm2": 3.0} for t in truth["defects"]]
    plain = _decode(layer_snapshot(frame, CAM, pose, Z, [lp.points for lp in loops], [], layer=4, pass_no=0,
                                   verdict="clean"))
    marked = _decode(layer_snapshot(frame, CAM, pose, Z, [lp.points for lp in loops], defects, layer=4, pass_no=0,
                                    verdict="1 defects, below threshold"))
    assert plain.shape == marked.shape and plain.shape[1] <= 800          # cropped to the part, scaled down
    assert plain.shape[0] < frame.shape[0]
    b, g, r = (marked.astype(int)[:, :, k] for k in range(3))
    green = (g > 150) & (r < 90) & (b < 90)
    red = (r > 170) & (g < 90) & (b < 90)
    assert green.sum() > 200                                            # the outline
    assert red.sum() > 30 and ((plain[:, :, 2] > 170) & (plain[:, :, 1] < 90)).sum() < red.sum() / 4
    # the circle sits where the defect projects (crop offset and scale undone)
    ys, xs = np.nonzero(red)
    ppm = CAM.px_per_mm(pose, Z)
    outline = np.vstack([CAM.project_xy(lp.points, Z, pose) for lp in loops])
    x0, y0 = np.maximum(0, np.floor(outline.min(axis=0) - 6.0 * ppm))
    x1 = min(frame.shape[1], np.ceil(outline.max(axis=0)[0] + 6.0 * ppm))
    scale = min(1.0, 800 / (x1 - x0))
    u, v = CAM.project_xy(np.array([[defects[0]["x_mm"], defects[0]["y_mm"]]]), Z, pose)[0]
    eu, ev = (u - x0) * scale, (v - y0) * scale
    assert xs.min() < eu < xs.max() and ys.min() < ev < ys.max(), ((eu, ev), (xs.min(), xs.max(), ys.min(), ys.max()))
    corner = marked[:30, :120].astype(int)
    assert (corner.max(axis=2) > 200).sum() > 50                        # the corner text


def test_verdicts():
    assert verdict_of({"judged": True, "defects_before": 0}) == "clean"
    assert verdict_of({"judged": True, "corrected": True, "passes": 2, "defects_before": 14, "defects_after": 3,
                       "escalated": True}) == "ironed x2: 14 -> 3 defects, escalated"
    assert verdict_of({"judged": False}) == "not judged"
    assert verdict_of({"judged": True, "defects_before": 5, "would_correct": True}).endswith("(not ironed)")


def test_a_calibration_that_cannot_project_still_gives_an_image():
    frame = np.full((480, 640), 90, np.uint8)
    out = _decode(layer_snapshot(frame, object(), (0, 0, 0), Z, [np.zeros((3, 2))], [{"x_mm": 1, "y_mm": 1}],
                                 layer=1, pass_no=0, verdict="clean"))
    assert out.shape == (480, 640, 3)


def test_the_component_side_serves_bytes_only():
    """hosts/moonraker/webcam.py and reportweb.py run in Moonraker's process: no numpy, no OpenCV."""
    import ast
    from pathlib import Path
    root = Path(__file__).resolve().parent.parent / "clp_klipper" / "hosts" / "moonraker"
    for name in ("webcam.py", "reportweb.py"):
        tree = ast.parse((root / name).read_text())
        mods = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        mods |= {(n.module or "").split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level == 0}
        assert not mods & {"numpy", "cv2"}, (name, mods)
        assert "report" not in {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level}, name
