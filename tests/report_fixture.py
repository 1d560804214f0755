"""A small, geometrically consistent report folder for the report and replay tests.

A square bellows-like ring (20 mm outside, a 12 mm chamber) printed in 0.2 mm
layers, photographed by a look-down head camera (15 px/mm): each frame is the
layer drawn by projecting its outline with the real camera model
(cv2.projectPoints), bright filament inside the outline and dark holes at
known bed positions, saved as a JPEG crop of the region of interest the way
the controller saves them. report.json follows the controller's format
(issue: the closed loop), plus per-frame capture geometry (pose, ROI).
This stands in for `clp simulate --report` output where that is not needed.
"""
from __future__ import annotations

import json
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np

from clp_klipper.vision.camera import CameraModel, look_down_T_CN

CENTER = (125.0, 105.0)
OUTER, INNER = 20.0, 12.0
LIFT = 1.0


def fixture_camera() -> CameraModel:
    f = 15.0 * 56.0   # 15 px/mm on a layer 56 mm below the camera
    K = np.array([[f, 0, 400.0], [0, f, 300.0], [0, 0, 1]])
    return CameraModel((800, 600), K, np.zeros(5), look_down_T_CN((0.0, -40.0, 55.0)))


def square(c, side):
    h = side / 2
    return np.array([[c[0] - h, c[1] - h], [c[0] + h, c[1] - h], [c[0] + h, c[1] + h], [c[0] - h, c[1] + h]])


def layer_loops():
    return [square(CENTER, OUTER), square(CENTER, INNER)[::-1]]


def capture_pose(z: float) -> tuple[float, float, float]:
    # The camera sits 40 mm behind the nozzle in Y: put the part under the optical axis.
    return (CENTER[0], CENTER[1] + 40.0, z + LIFT)


def wall_points(rng, n):
    """n points in the ring between the chamber and the outside, away from the edges."""
    pts = []
    while len(pts) < n:
        p = rng.uniform(-OUTER / 2 + 1.2, OUTER / 2 - 1.2, 2)
        if np.max(np.abs(p)) > INNER / 2 + 1.2:
            pts.append((CENTER[0] + p[0], CENTER[1] + p[1]))
    return pts


def render_frame(cam: CameraModel, z: float, holes, hole_r_mm: float = 0.45, seed: int = 0) -> np.ndarray:
    """A full camera frame of the layer: grey bed, bright filament inside the outline, dark holes."""
    rng = np.random.default_rng(seed)
    img = np.full((cam.height, cam.width, 3), 60, np.uint8)
    pose = capture_pose(z)
    polys = [np.round(cam.project_xy(lp, z, pose)).astype(np.int32) for lp in layer_loops()]
    mask = np.zeros((cam.height, cam.width), np.uint8)
    for p in polys:
        layer = np.zeros_like(mask)
        cv2.fillPoly(layer, [p], 255)
        mask ^= layer
    img[mask > 0] = (205, 210, 215)
    ppm = cam.px_per_mm(pose, z)
    for x, y in holes:
        c = cam.project_xy(np.array([[x, y]]), z, pose)[0]
        cv2.circle(img, (int(round(c[0])), int(round(c[1]))), max(2, int(round(hole_r_mm * ppm))), (25, 25, 25), -1)
    noise = rng.normal(0, 4, img.shape)
    return np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)


def roi_of(cam: CameraModel, z: float, margin_px: int = 20) -> tuple[int, int, int, int]:
    px = cam.project_xy(layer_loops()[0], z, capture_pose(z))
    x0, y0 = np.floor(px.min(axis=0)).astype(int) - margin_px
    x1, y1 = np.ceil(px.max(axis=0)).astype(int) + margin_px
    return int(max(0, x0)), int(max(0, y0)), int(min(cam.width, x1)), int(min(cam.height, y1))


def make_report(out: Path, n_layers: int = 12, threshold: int = 3, seed: int = 3, frames: bool = True,
                loops: bool = True, counts: list[int] | None = None, hole_r_mm: float = 0.45) -> Path:
    """Write report.json (+ frames, camera.yaml) into `out`; returns `out`.

    `counts`: defects per layer (default: a seeded mix of clean and defective layers)."""
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    cam = fixture_camera()
    cam.save(out / "camera.yaml")
    counts = counts if counts is not None else [int(v) for v in rng.choice([0, 0, 1, 2, 3, 4, 6], n_layers)]
    layers, area = [], float(np.pi * hole_r_mm ** 2)
    for k, n in enumerate(counts):
        index, z = k + 1, round(0.2 * (k + 1), 3)
        holes = wall_points(rng, n)
        corrected = n >= threshold
        sealed = [h for h in holes if rng.random() < 0.7] if corrected else []
        left = [h for h in holes if h not in sealed] if corrected else holes
        pose, roi = capture_pose(z), roi_of(cam, z)
        names, captures = [], []
        inspections = [[{"x_mm": x, "y_mm": y, "area_mm2": area} for x, y in holes]]
        if corrected:
            inspections.append([{"x_mm": x, "y_mm": y, "area_mm2": area} for x, y in left])
        for p, hs in enumerate([holes] + ([left] if corrected else [])):
            name = f"L{index:03d}_{'raw' if p == 0 else f'p{p}'}.jpg"
            if frames:
                full = render_frame(cam, z, hs, hole_r_mm, seed=seed * 1000 + index * 10 + p)
                x0, y0, x1, y1 = roi
                cv2.imwrite(str(out / name), full[y0:y1, x0:x1], [cv2.IMWRITE_JPEG_QUALITY, 90])
            names.append(name)
            captures.append({"frame": name, "pass": p, "pose": list(pose), "roi": list(roi)})
        correct_s = 24.0 if corrected else 0.0
        dur = {"move": 0.4, "settle": 0.2, "capture": 0.05, "detect": 0.03, "correct": correct_s}
        lay = {"index": index, "z": z, "judged": True, "defects_before": n, "passes": 1 if corrected else 0,
               "defects_after": len(left), "corrected": corrected,
               "escalated": bool(corrected and left), "frames": names, "captures": captures,
               "durations_s": dur, "added_time_s": round(sum(dur.values()), 3), "inspections": inspections}
        if loops:
            lay["loops"] = [lp.round(3).tolist() for lp in layer_loops()]
        layers.append(lay)
    if len(layers) >= 5:   # one layer the camera failed on: recorded, not judged
        layers[4].update(judged=False, defects_before=None, defects_after=None, corrected=False, escalated=False,
                         passes=0, inspections=[], frames=[], captures=[], error="camera: no frame within 5.0 s")
    corrected_layers = sum(1 for l in layers if l["corrected"])
    remaining = sum((l["defects_after"] if l["corrected"] else l["defects_before"]) or 0 for l in layers)
    added = sum(l["added_time_s"] for l in layers)
    open_loop = 30.0 * n_layers
    rep = {"schema": 1, "file": "ring.gcode", "started": "2026-12-13T05:00:00+00:00",
           "settings": {"threshold": threshold, "max_passes": 1, "escalation": "notify", "shadow": False,
                        "detect": {}, "calibration": "camera.yaml", "preset": "medium"},
           "layers": layers,
           "summary": {"layers": len(layers), "inspected": sum(1 for l in layers if l["judged"]),
                       "corrected_layers": corrected_layers, "defects_remaining": remaining,
                       "time_open_loop_s": open_loop, "time_closed_loop_s": open_loop + added,
                       "time_overhead_pct": round(100 * added / open_loop, 2)}}
    (out / "report.json").write_text(json.dumps(rep, indent=1))
    return out


def with_vision_extras(rep: dict, drift_mm_per_layer: float = 0.0, gaps_on: tuple[int, ...] = (),
                       poor_fit_on: tuple[int, ...] = (), learned_from: tuple[int, ...] = ()) -> dict:
    """The fixture's layers in the controller's inspection format, with the vision extras:
    registration (dx growing by `drift_mm_per_layer`), holes, gaps on `gaps_on`, tally, normal look."""
    for lay in rep["layers"]:
        old = lay.get("inspections") or []
        i = lay["index"]
        new = []
        for p, dets in enumerate(old):
            gaps = []
            if i in gaps_on and p == 0:
                gaps = [{"x_mm": 118.0, "y_mm": 105.0, "length_mm": 4.92, "width_mm": 0.51, "angle_deg": 90.0, "weight": 3},
                        {"x_mm": 132.0, "y_mm": 101.0, "length_mm": 1.99, "width_mm": 0.47, "angle_deg": 0.0, "weight": 1}]
            holes = len(dets)
            tally = holes + sum(g["weight"] for g in gaps)
            reg = {"dx_mm": round(0.02 + drift_mm_per_layer * (i - 1), 3), "dy_mm": -0.05, "deg": 0.1, "scale": 1.002,
                   "fit": 2.8, "ok": i not in poor_fit_on}
            look = {"tail": 0.87, "q50": 1.0, "texture": 0.02, "layer_tail": 0.85 + 0.002 * i}
            if learned_from and i > max(learned_from):
                look.update(tail=0.875, learned=True)
            ins = {"pass": p, "count": holes + len(gaps), "tally": tally,
                   "defects": dets + [{**g, "kind": "gap", "area_mm2": g["length_mm"] * g["width_mm"]} for g in gaps],
                   "registration": reg, "holes": holes, "normal_look": look}
            if gaps:
                ins["gaps"] = gaps
            new.append(ins)
            if p == 0:
                lay["defects_before"] = tally
        lay["inspections"] = new
    if learned_from:
        rep["summary"]["normal_look"] = {"ready": True, "layers": len(learned_from), "from_layers": list(learned_from),
                                         "tail": 0.875, "texture": 0.0213}
    return rep


# ---------------------------------------------------------------- reading the pages back
class Page(HTMLParser):
    """Collects elements (tag, attrs, the id of the enclosing section) and visible text."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.elements: list[tuple[str, dict, str | None]] = []
        self.stack: list[tuple[str, dict]] = []
        self.text: list[str] = []
        self.errors: list[str] = []

    VOID = {"meta", "img", "br", "hr", "input", "link", "source", "wbr", "area", "col", "embed"}

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        section = next((x[1].get("aria-labelledby") for x in reversed(self.stack) if x[0] == "section"), None)
        self.elements.append((tag, a, section))
        if tag not in self.VOID:
            self.stack.append((tag, a))

    def handle_startendtag(self, tag, attrs):
        section = next((x[1].get("aria-labelledby") for x in reversed(self.stack) if x[0] == "section"), None)
        self.elements.append((tag, dict(attrs), section))

    def handle_endtag(self, tag):
        if tag in self.VOID:
            return
        if not self.stack or self.stack[-1][0] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1][0] if self.stack else 'nothing'}")
            while self.stack and self.stack[-1][0] != tag:
                self.stack.pop()
        if self.stack:
            self.stack.pop()

    def handle_data(self, data):
        if self.stack and self.stack[-1][0] in ("style", "title") and len(self.stack) < 4:
            return
        self.text.append(data)

    def find(self, tag, section=None, **attrs):
        return [a for t, a, s in self.elements if t == tag and (section is None or s == section)
                and all(a.get(k) == v for k, v in attrs.items())]


def parse(path: Path) -> Page:
    p = Page()
    p.feed(path.read_text(encoding="utf-8"))
    p.close()
    return p
