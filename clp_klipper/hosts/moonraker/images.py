"""GET /server/clp/image?layer=N&kind=raw|annotated[&job_id=ID]

`raw`: the frame the controller kept for the layer's first inspection (the JPEG
crop in the report folder). `annotated`: that frame with the layer's external
perimeters (projected with the calibration from the capture pose) in green and
each detected defect circled in red. The answer is the JPEG itself
(Content-Type image/jpeg), over HTTP only.

The component reads files only: a raw frame as the controller saved it; an
annotated one as the image worker drew it (`layer_image`, with OpenCV, in the
worker), written next to it. Moonraker's process never imports numpy or OpenCV.
"""
from __future__ import annotations

import json
import os
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from .component import ClpKlipper

KINDS = ("raw", "annotated")


async def image_for(comp: "ClpKlipper", web_request) -> tuple[int, str, bytes]:
    """(layer, kind, JPEG) of one image request; errors as the server's 400 / 404. One
    implementation for the component's HTTP endpoint and the agent's method."""
    layer = web_request.get_int("layer")
    kind = web_request.get_str("kind", "raw").lower()
    if kind not in KINDS:
        raise comp.server.error(f"kind must be raw or annotated, got {kind!r}", 400)
    d = comp.report_folder(web_request.get_str("job_id", None))
    if not d:
        raise comp.server.error("no clp report yet", 404)
    try:
        if kind == "raw":
            return layer, kind, await comp.eventloop.run_in_thread(raw_image, d, layer)
        path = await comp.pool.call("image", deadline=30.0, report_dir=d, layer=layer, kind=kind)
        return layer, kind, await comp.eventloop.run_in_thread(_read_bytes, path)
    except FileNotFoundError as exc:
        raise comp.server.error(str(exc), 404) from None
    except Exception as exc:  # noqa: BLE001 - RemoteError / WorkerLost from the worker
        if getattr(exc, "kind", None) == "FileNotFoundError":
            raise comp.server.error(str(exc), 404) from None
        raise comp.server.error(f"the annotated image could not be drawn: {exc}", 500) from None


def _read_bytes(path: str) -> bytes:
    with open(path, "rb") as fh:
        return fh.read()


def register_image_endpoint(comp: "ClpKlipper") -> None:
    from moonraker.common import RequestType, TransportType  # only inside Moonraker

    async def handler(web_request):
        return (await image_for(comp, web_request))[2]

    comp.server.register_endpoint("/server/clp/image", RequestType.GET, handler, transports=TransportType.HTTP,
                                  wrap_result=False, content_type="image/jpeg")


def _layer_entry(report_dir: str, layer: int) -> dict:
    path = os.path.join(report_dir, "report.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"no report.json in {report_dir} yet")
    with open(path, "r", encoding="utf-8") as fh:
        rep = json.load(fh)
    for e in rep.get("layers", []):
        if int(e.get("index", -1)) == layer:
            return e
    raise FileNotFoundError(f"layer {layer} has no record in the report")


def _frame(report_dir: str, layer: int) -> tuple[dict, dict | None, str]:
    """The layer's report entry, its first capture, and the path of its saved frame."""
    e = _layer_entry(report_dir, layer)
    caps = [c for c in e.get("captures", []) if c.get("pass") == 0 and "_full" not in str(c.get("frame"))]
    cap = caps[0] if caps else None
    name = cap["frame"] if cap else next((f for f in e.get("frames", []) if "_raw" in f), None)
    if not name or not os.path.exists(os.path.join(report_dir, name)):
        raise FileNotFoundError(f"layer {layer} has no saved frame (frames: all|flagged|none in the policy)")
    return e, cap, os.path.join(report_dir, name)


def raw_image(report_dir: str, layer: int) -> bytes:
    return _read_bytes(_frame(report_dir, layer)[2])


def layer_image(report_dir: str, layer: int, kind: str) -> bytes:
    """The layer's JPEG, `raw` or `annotated` (in the image worker: OpenCV)."""
    import cv2
    import numpy as np

    e, cap, path = _frame(report_dir, layer)
    data = _read_bytes(path)
    if kind == "raw":
        return data
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    try:
        _annotate(img, report_dir, e, cap)
    except Exception:  # noqa: BLE001 - an image without overlay beats none
        cv2.putText(img, "no overlay (calibration?)", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 255), 2)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    if not ok:
        raise RuntimeError("could not encode the annotated frame")
    return buf.tobytes()


def _annotate(img, report_dir: str, e: dict, cap: dict | None) -> None:
    import cv2
    import numpy as np

    from ...vision.camera import CameraModel

    cal = CameraModel.from_yaml(os.path.join(report_dir, "camera.yaml"))
    pose = tuple(e.get("pose") or (cap or {}).get("pose") or ())
    if len(pose) != 3:
        raise ValueError("no capture pose")
    roi = (cap or {}).get("roi") or [0, 0, 0, 0]
    off = np.array([roi[0], roi[1]], float)
    z = float(e.get("z", 0.0))
    with open(os.path.join(report_dir, "report.json"), "r", encoding="utf-8") as fh:
        rep = json.load(fh)
    loops = e.get("loops") or rep.get("outline") or []
    for lp in loops:
        pts = np.asarray(lp, float)
        if len(pts) < 2:
            continue
        px = cal.project_xy(pts[:, :2], z, pose) - off
        cv2.polylines(img, [np.round(px).astype(np.int32)], True, (0, 200, 0), 1, cv2.LINE_AA)
    insp = [i for i in e.get("inspections", []) if i.get("pass") == 0]
    for d in (insp[0].get("defects", []) if insp else []):
        if d.get("x_mm") is None:
            continue
        p = cal.project_xy(np.array([[d["x_mm"], d["y_mm"]]], float), z, pose)[0] - off
        r = max(6, int(round(np.sqrt(max(d.get("area_mm2") or 0.2, 0.05)) * cal.px_per_mm(pose, z) * 1.5)))
        cv2.circle(img, (int(round(p[0])), int(round(p[1]))), r, (0, 0, 255), 2, cv2.LINE_AA)
