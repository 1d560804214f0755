"""The per-print report folder: report.json plus JPEG frames.

    w = ReportWriter(report_dir, file="bellow.gcode", settings=policy.to_dict())
    name = w.save_frame(7, "raw", image, roi=(x0, y0, x1, y1))     -> "L007_raw.jpg" (the ROI crop)
    name = w.save_frame(7, "full", image)                           -> "L007_full.jpg" (flagged layers only)
    w.add_layer(record_dict); w.finish(summary) -> report dict

report.json (written atomically, after every layer at most every `flush_s`
seconds and at the end, so a crash leaves a readable report):
    {"file", "started", "finished", "settings", "layers": [...], "summary": {...}}
The layer and summary keys are documented in docs/control.md.
With `report_dir=None` nothing is written; the report dict is still built.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import time
from typing import Any

import cv2
import numpy as np

REPORT_NAME = "report.json"
SCHEMA = 1


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def write_json_atomic(path: str, obj: Any) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(obj, fh, indent=1, default=_jsonable)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _jsonable(o: Any):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (set, tuple)):
        return list(o)
    return str(o)


class ReportWriter:
    def __init__(self, report_dir: str | None, file: str | None, settings: dict, jpeg_quality: int = 80,
                 flush_s: float = 2.0, extra: dict | None = None):
        self.dir = os.path.abspath(os.path.expanduser(report_dir)) if report_dir else None
        self.jpeg_quality = int(jpeg_quality)
        self.flush_s = flush_s
        self._last_flush = 0.0
        self.data: dict[str, Any] = {"schema": SCHEMA, "file": file, "started": _now(), "finished": None,
                                     "settings": settings, "layers": [], "summary": {}}
        if extra:
            self.data.update(extra)
        if self.dir:
            os.makedirs(self.dir, exist_ok=True)
            self.flush(force=True)

    @property
    def path(self) -> str | None:
        return os.path.join(self.dir, REPORT_NAME) if self.dir else None

    def save_frame(self, layer: int, tag: str, image: np.ndarray | None,
                   roi: tuple[int, int, int, int] | None = None) -> str | None:
        """Write a JPEG (the ROI crop when given) and return its file name, or None."""
        if not self.dir or image is None or not isinstance(image, np.ndarray) or image.size == 0:
            return None
        img = image
        if roi is not None:
            h, w = image.shape[:2]
            x0, y0, x1, y1 = (int(round(v)) for v in roi)
            x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
            if x1 - x0 >= 2 and y1 - y0 >= 2:
                img = image[y0:y1, x0:x1]
        name = self.frame_name(layer, tag)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            return None
        path = os.path.join(self.dir, name)
        tmp = f"{path}.tmp{os.getpid()}"
        with open(tmp, "wb") as fh:
            fh.write(buf.tobytes())
        os.replace(tmp, path)
        return name

    def due(self) -> bool:
        """The next add_layer writes report.json (else it only adds in memory)."""
        return bool(self.dir) and time.monotonic() - self._last_flush >= self.flush_s

    @staticmethod
    def frame_name(layer: int, tag: str) -> str:
        return f"L{layer:03d}_{tag}.jpg"

    def add_layer(self, layer: dict) -> None:
        self.data["layers"].append(layer)
        self.flush()

    def flush(self, force: bool = False) -> None:
        if not self.dir:
            return
        now = time.monotonic()
        if force or now - self._last_flush >= self.flush_s:
            write_json_atomic(self.path, self.data)
            self._last_flush = now

    def finish(self, summary: dict) -> dict:
        self.data["summary"] = summary
        self.data["finished"] = _now()
        self.flush(force=True)
        if self.dir:
            _write_html(self.dir)
        return self.data


def _write_html(report_dir: str) -> None:
    """The report page (clp_klipper/report) when that package is installed; never fatal."""
    try:
        from ..report import write_report_html
    except ImportError:
        return
    try:
        write_report_html(report_dir)
    except Exception:  # a broken page must not lose the report.json already written
        pass
