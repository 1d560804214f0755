"""What the report finds beside report.json: the G-code the print ran (for the part's outline) and the camera."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import ClpError
from .charts import bbox_of
from .common import lenient_float
from .reading import LayerRow, loops_of

PACKAGE_DATA = Path(__file__).resolve().parent.parent / "data"


def gcode_path(rep: dict, report_dir: Path) -> Path | None:
    """The G-code the print ran, when it can still be found: as recorded, beside the report,
    or (for the demo's files) among the bundled bellows slices."""
    s = rep.get("settings") if isinstance(rep.get("settings"), dict) else {}
    cands = [c for c in (rep.get("gcode"), s.get("gcode"), rep.get("file"), s.get("file")) if isinstance(c, str) and c]
    for cand in cands:
        p = Path(os.path.expanduser(cand))
        for q in ([p] if p.is_absolute() else [report_dir / p, Path.cwd() / p]) + [report_dir / p.name]:
            if q.is_file():
                return q
    for cand in cands:
        name = Path(cand).name
        for q in (PACKAGE_DATA / name, PACKAGE_DATA / f"{name}.gz"):
            if name and q.is_file() and q.suffix in (".gz", ".gcode"):
                return q
    return None


def load_print_file(path: Path):
    """The layer index of the print's G-code (`gcode.index.index_file`: .gcode or .gcode.gz),
    or None when it cannot be used: the report shows what it has without it."""
    from ..gcode.index import index_file

    try:
        return index_file(str(path))
    except (ClpError, OSError):
        return None


def part_outline(rep: dict, rows: list[LayerRow], report_dir: Path) -> tuple[list[np.ndarray], str]:
    """The part's outline in bed XY: recorded loops, else the G-code's, else a bounding box."""
    top = loops_of({"loops": rep.get("outline") or []})
    if top:
        return top, "recorded in report.json"
    with_loops = [r for r in rows if r.loops]
    if with_loops:
        return _widest(r.loops for r in with_loops), "the layers' external perimeters recorded in report.json"
    gpath = gcode_path(rep, report_dir)
    pf = load_print_file(gpath) if gpath else None
    if pf is not None and getattr(pf, "layers", None):
        wanted = {r.index for r in rows}
        cands = [[np.asarray(lp.points, float) for lp in lay.loops]
                 for lay in pf.layers if (not wanted or lay.index in wanted) and lay.loops]
        if cands:
            return _widest(cands), f"external perimeters from {gpath.name}"
    boxes = [b for b in (_layer_bbox(lay) for lay in rep.get("layers") or [] if isinstance(lay, dict)) if b]
    if boxes:
        b = (min(x[0] for x in boxes), min(x[1] for x in boxes), max(x[2] for x in boxes), max(x[3] for x in boxes))
        return [np.array([[b[0], b[1]], [b[2], b[1]], [b[2], b[3]], [b[0], b[3]]])], "bounding box of the layers"
    return [], "none recorded (G-code not found): defect positions only"


def _layer_bbox(lay: dict):
    b = lay.get("bbox")
    if isinstance(b, (list, tuple)) and len(b) == 4 and all(lenient_float(v) is not None for v in b):
        return tuple(float(v) for v in b)
    return None


def _widest(layers_loops: Iterable[list[np.ndarray]]) -> list[np.ndarray]:
    """The loops of the layer with the largest footprint (the part's silhouette, roughly)."""
    best, best_area = [], -1.0
    for loops in layers_loops:
        box = bbox_of(loops)
        if box is None:
            continue
        area = (box[2] - box[0]) * (box[3] - box[1])
        if area > best_area:
            best, best_area = loops, area
    return best


def load_calibration(rep: dict, report_dir: Path, override: str | None = None):
    """The camera the print used: --calibration, report.json's, or camera.yaml beside it."""
    from ..errors import CalibrationError
    from ..vision.camera import CameraModel

    if override:
        return CameraModel.from_yaml(override)
    s = rep.get("settings") if isinstance(rep.get("settings"), dict) else {}
    for cand in (rep.get("calibration"), s.get("calibration")):
        if isinstance(cand, dict):
            return CameraModel.from_dict(cand, source="report.json")
        if isinstance(cand, str) and cand:
            p = Path(os.path.expanduser(cand))
            p = p if p.is_absolute() else report_dir / p
            if p.is_file():
                return CameraModel.from_yaml(p)
    for name in ("camera.yaml", "calibration.yaml"):
        if (report_dir / name).is_file():
            return CameraModel.from_yaml(report_dir / name)
    raise CalibrationError(f"{report_dir}: no camera calibration recorded: pass --calibration CAL.yaml "
                           "(the one the print used)")
