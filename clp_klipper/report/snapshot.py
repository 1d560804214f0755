"""The inspected layer as one annotated JPEG (the `clp` webcam image).

`layer_snapshot` is pure: a frame, where the layer's outline and defects are in it
(projected with the camera model from the capture pose), and the layer's verdict in;
JPEG bytes out. The host renders it once per inspected layer and writes it to a file
that Moonraker serves as a webcam snapshot (hosts/moonraker/webcam.py).

Drawn: the layer's external perimeters (green), each defect circled and numbered in
the order the inspection lists them (red), and in the top-left corner the layer, the
inspection pass the frame belongs to and the verdict. The image is cropped to the
outline (with a margin) and scaled to at most `width` px, so a 4K frame becomes a
small JPEG a browser polls cheaply.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import cv2
import numpy as np

GREEN = (0, 200, 0)
RED = (40, 40, 230)
MARGIN_MM = 6.0


def verdict_of(rec: Any) -> str:
    """The layer's verdict in a few words (a LayerRecord or its dict)."""
    get = rec.get if isinstance(rec, dict) else (lambda k, d=None: getattr(rec, k, d))
    if get("error"):
        return "not judged"
    if not get("judged"):
        return "not judged"
    before, after, passes = get("defects_before"), get("defects_after"), get("passes") or 0
    if get("corrected"):
        left = "?" if after is None else after
        tail = ", escalated" if get("escalated") else ""
        return f"ironed x{passes}: {before} -> {left} defects{tail}"
    if get("would_correct"):
        return f"{_n(before)}, over threshold (not ironed)"
    return "clean" if not before else f"{_n(before)}, below threshold"


def _n(count) -> str:
    return "1 defect" if count == 1 else f"{count} defects"


def layer_snapshot(frame: np.ndarray, camera, pose: Sequence[float], z: float, loops: Sequence[np.ndarray],
                   defects: Sequence[dict], *, layer: int, pass_no: int, verdict: str, width: int = 800,
                   quality: int = 80) -> bytes:
    """The annotated JPEG of one inspected layer. `loops`: (N, 2) bed-mm outlines; `defects`:
    the inspection's defect dicts (x_mm, y_mm, area_mm2). A calibration that cannot project
    here gives the frame without overlay, still with the corner text."""
    img = frame if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    img = np.ascontiguousarray(img[:, :, :3])
    h, w = img.shape[:2]
    polys: list[np.ndarray] = []
    marks: list[tuple[float, float, float]] = []
    box = (0, 0, w, h)
    try:
        pose = tuple(float(v) for v in pose)
        ppm = float(camera.px_per_mm(pose, z))
        for lp in loops:
            pts = np.asarray(lp, float).reshape(-1, 2)
            if len(pts) >= 2:
                px = camera.project_xy(pts, z, pose)
                if np.all(np.isfinite(px)):
                    polys.append(px)
        located = [d for d in defects if d.get("x_mm") is not None and d.get("y_mm") is not None]
        if located:
            px = camera.project_xy(np.array([[d["x_mm"], d["y_mm"]] for d in located], float), z, pose)
            for (u, v), d in zip(px, located):
                if np.isfinite(u) and np.isfinite(v):
                    marks.append((u, v, math.sqrt(max(d.get("area_mm2") or 0.0, 0.05) / math.pi) * ppm))
        if polys:
            allp = np.vstack(polys)
            m = MARGIN_MM * ppm
            x0, y0 = np.floor(allp.min(axis=0) - m).astype(int)
            x1, y1 = np.ceil(allp.max(axis=0) + m).astype(int)
            x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
            if x1 - x0 >= 16 and y1 - y0 >= 16:
                box = (int(x0), int(y0), int(x1), int(y1))
    except Exception:  # noqa: BLE001 - an image without overlay beats none
        polys, marks = [], []
    x0, y0, x1, y1 = box
    crop = img[y0:y1, x0:x1]
    scale = min(1.0, width / max(1, crop.shape[1]))
    out = cv2.resize(crop, (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale))),
                     interpolation=cv2.INTER_AREA) if scale < 1 else crop.copy()
    off = np.array([x0, y0], float)
    for px in polys:
        q = np.round((px - off) * scale).astype(np.int32)
        cv2.polylines(out, [q], True, GREEN, 2, cv2.LINE_AA)
    for k, (u, v, r) in enumerate(marks, start=1):
        c = (int(round((u - x0) * scale)), int(round((v - y0) * scale)))
        rr = max(7, int(round(r * scale)) + 4)
        cv2.circle(out, c, rr, RED, 2, cv2.LINE_AA)
        _text(out, str(k), (c[0] + rr + 2, c[1] - rr + 2), 0.5, RED)
    _corner(out, [f"layer {layer}  pass {pass_no}", verdict])
    ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("could not encode the snapshot")
    return buf.tobytes()


def _text(img: np.ndarray, s: str, org: tuple[int, int], size: float, colour) -> None:
    cv2.putText(img, s, org, cv2.FONT_HERSHEY_SIMPLEX, size, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, s, org, cv2.FONT_HERSHEY_SIMPLEX, size, colour, 1, cv2.LINE_AA)


def _corner(img: np.ndarray, lines: list[str]) -> None:
    """The layer, the pass and the verdict on a dark band in the top-left corner."""
    size = 0.5 if img.shape[1] >= 320 else 0.35
    sizes = [cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, size, 1)[0] for s in lines]
    lh = max(s[1] for s in sizes) + 8
    bw = min(img.shape[1], max(s[0] for s in sizes) + 16)
    bh = min(img.shape[0], lh * len(lines) + 6)
    band = img[:bh, :bw]
    band[:] = (band * 0.35).astype(img.dtype)
    for i, s in enumerate(lines):
        _text(img, s, (6, lh * (i + 1)), size, (255, 255, 255))


def placeholder(text: str = "clp: no layer inspected yet", size: tuple[int, int] = (640, 480)) -> bytes:
    """The idle image (the package ships one made with this; the component only reads it)."""
    w, h = size
    img = np.full((h, w, 3), 40, np.uint8)
    for i, s in enumerate(text.split("\n")):
        tw = cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, 0.8, 2)[0][0]
        cv2.putText(img, s, ((w - tw) // 2, h // 2 + 34 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (200, 200, 200), 2, cv2.LINE_AA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    return buf.tobytes()
