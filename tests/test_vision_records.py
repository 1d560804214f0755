"""What the vision core hands the controller's records: the registration correction, holes,
gaps and the normal look per inspection, and the drift of the correction across layers."""
from __future__ import annotations

from clp_klipper.bench.vision import bellows_file
from clp_klipper.bench.vision_real import transform_loops
from clp_klipper.control.controller import LayerRecord, registration_summary, steps_vision_extras
from clp_klipper.gcode.moves import layer_moves
from clp_klipper.vision.camera import CameraModel
from clp_klipper.vision.detect import detect
from clp_klipper.vision.pose import capture_pose
from clp_klipper.vision.render import render_layer

CAM = CameraModel.example()


def test_a_slipping_mount_shows_as_drift_across_layers():
    pf = bellows_file(0.2)
    recs = []
    for k, idx in enumerate((40, 41, 42, 43)):
        lay = pf.layer(idx)
        pose = capture_pose(lay.bbox, lay.z, CAM)
        img, _ = render_layer(CAM, pose, lay.z, layer_moves(pf, lay), below=layer_moves(pf, pf.layer(idx - 1)),
                              height=lay.height, colour="blue", seed=k)
        # the camera model believes the part 0.2 mm further in +x at every layer: a mount slipping
        det = detect(img, transform_loops(lay.loops, -0.2 * k, 0.0, 0.0), lay.z, CAM, pose)
        extras = steps_vision_extras(det)
        assert extras["registration"]["ok"] and extras["holes"] == 0 and "normal_look" in extras
        r = LayerRecord(index=idx, z=lay.z, judged=True)
        r.inspections.append({"pass": 0, "count": det.count, **extras})
        recs.append(r)
    s = registration_summary(recs)
    assert s["layers"] == 4 and s["poor_fits"] == 0
    assert 0.45 <= s["drift_mm"] <= 0.75 and s["drift_layer"] == 43, s
    assert registration_summary([LayerRecord(index=1, z=0.2)]) is None
