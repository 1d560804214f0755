"""Frames in the report: thumbnails with the defects circled, links to the full frames."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from .common import AFTER, ANNOTATED, BEFORE, THUMB_WIDTH, THUMBS, lenient_int, esc, write_atomic
from .reading import LayerRow, pose_of

def make_thumbnail(src: Path, dst: Path, width: int = THUMB_WIDTH, marks: Sequence[tuple] = (),
                   annotated: Path | None = None, newer_than: float = 0.0) -> bool:
    """A small JPEG of a frame, with `marks` (u, v, r px in the frame, BGR colour) circled; with
    `annotated`, the full-size frame with the same circles too. Kept when already up to date."""
    import cv2

    try:
        fresh = max(src.stat().st_mtime, newer_than)
        if dst.is_file() and dst.stat().st_mtime >= fresh and (annotated is None or
                                                               (annotated.is_file() and annotated.stat().st_mtime >= fresh)):
            return True
        img = cv2.imread(str(src), cv2.IMREAD_COLOR)
    except OSError:
        return False
    if img is None or img.size == 0:
        return False
    h, w = img.shape[:2]
    scale = min(1.0, width / w)
    small = cv2.resize(img, (max(1, int(round(w * scale))), max(1, int(round(h * scale)))),
                       interpolation=cv2.INTER_AREA) if scale < 1 else img.copy()
    for u, v, r, colour in marks:
        # Thick enough to see on a 160 px thumbnail; the circle sits just outside the defect.
        cv2.circle(small, (int(round(u * scale)), int(round(v * scale))), max(5, int(round(r * scale)) + 3), colour, 2, cv2.LINE_AA)
    if annotated is not None and marks:
        big = img.copy()
        t = max(2, int(round(min(w, h) / 300)))
        for u, v, r, colour in marks:
            cv2.circle(big, (int(round(u)), int(round(v))), int(round(r)) + 4 * t, colour, t, cv2.LINE_AA)
        if not _imwrite(annotated, big, 80):   # the frames' own quality: the folder stays small
            return False
    return _imwrite(dst, small, 80)


def _imwrite(path: Path, img, quality: int) -> bool:
    import cv2

    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, buf.tobytes())
    return True


def frame_geometry(row: LayerRow, name: str):
    """(inspection pass, nozzle pose, crop offset) of a saved frame, or None when it cannot be placed."""
    cap = row.captures.get(name, {})
    stem_tag = Path(name).stem.rsplit("_", 1)[-1].lower()
    p = lenient_int(cap.get("pass"))
    if p is None:
        p = int(stem_tag[1:]) if stem_tag[:1] == "p" and stem_tag[1:].isdigit() else 0
    pose = pose_of(cap.get("pose")) or row.pose
    roi = cap.get("roi")
    if ("roi" not in cap and stem_tag != "full") or pose is None or row.z is None:
        return None         # e.g. a crop whose box was not recorded
    off = (roi[0], roi[1]) if isinstance(roi, (list, tuple)) and len(roi) == 4 else (0, 0)
    return p, pose, off


def defect_marks(cam, z: float, pose, off, dets: list[dict], colour: str) -> list[tuple]:
    """Circles (u, v, r px in the saved frame, BGR) around located defects."""
    if cam is None or not dets:
        return []
    xy = np.array([[d["x_mm"], d["y_mm"]] for d in dets], float)
    try:
        px = cam.project_xy(xy, z, pose)
        ppm = cam.px_per_mm(pose, z, at_xy=xy[0])
    except Exception:   # a calibration that cannot project here: no circles, still a thumbnail
        return []
    out = []
    for (u, v), d in zip(px, dets):
        r = math.sqrt(max(d.get("area_mm2") or 0.0, 0.05) / math.pi) * ppm
        if np.isfinite(u) and np.isfinite(v):
            out.append((u - off[0], v - off[1], r, _bgr(colour)))
    return out


def frame_marks(row: LayerRow, name: str, k: int, cam) -> list[tuple]:
    """Where the recorded defects of this frame's inspection are in the frame (px), to circle them."""
    geo = frame_geometry(row, name) if cam is not None and row.defects else None
    if geo is None or geo[0] >= len(row.defects):
        return []
    p, pose, off = geo
    return defect_marks(cam, row.z, pose, off, row.defects[p], BEFORE if p == 0 else AFTER)


def _bgr(hex_colour: str) -> tuple[int, int, int]:
    return tuple(int(hex_colour[i:i + 2], 16) for i in (5, 3, 1))


def _frame_label(name: str, k: int) -> str:
    stem = Path(name).stem.lower()
    if stem.endswith("full"):
        return "full frame"
    if stem.endswith("raw") or k == 0:
        return "before"
    tail = stem.rsplit("_", 1)[-1]
    if tail.startswith("p") and tail[1:].isdigit():
        return f"after pass {int(tail[1:])}"
    return f"frame {k + 1}"


def is_full(name: str) -> bool:
    return Path(name).stem.lower().endswith("_full")


def _frame_files(row: LayerRow, name: str, k: int, report_dir: Path, cam, newer_than: float):
    """(thumbnail, link target) for a frame, or None when the frame file is missing."""
    src = report_dir / name
    if not src.is_file() or report_dir.resolve() not in src.resolve().parents:
        return None
    marks = frame_marks(row, name, k, cam)
    stem = Path(name).stem + ".jpg"
    thumb, ann = Path(THUMBS) / stem, (Path(ANNOTATED) / stem if marks else None)
    ok = make_thumbnail(src, report_dir / thumb, marks=marks, annotated=report_dir / ann if ann else None,
                        newer_than=newer_than)
    if not ok:
        return Path(name).as_posix(), Path(name).as_posix(), 0
    return thumb.as_posix(), (ann or Path(name)).as_posix(), len(marks)


def frames_html(row: LayerRow, report_dir: Path, cam=None, newer_than: float = 0.0) -> str:
    """Thumbnails of a layer's frames (defects circled), each a link to the full-size frame; a
    full camera frame, when saved, is linked from the first inspection's caption."""
    full = [n for n in row.frames if is_full(n) and (report_dir / n).is_file()]
    full_link = f' · <a href="{esc(Path(full[0]).as_posix())}">full frame</a>' if full else ""
    cells = []
    for k, name in enumerate(n for n in row.frames if not is_full(n)):
        label = _frame_label(name, k)
        alt = f"Layer {row.index} {label}"
        got = _frame_files(row, name, k, report_dir, cam, newer_than)
        if got is None:
            cells.append(f'<figure class="frame missing"><div class="ph">frame missing</div><figcaption>{esc(label)}</figcaption></figure>')
            continue
        img_src, href, n_marks = got
        circled = f", {n_marks} defect(s) circled" if n_marks else ""
        original = f' · <a href="{esc(Path(name).as_posix())}">original</a>' if href != Path(name).as_posix() else ""
        extra = full_link if label == "before" else ""
        cells.append(f'<figure class="frame"><a href="{esc(href)}" title="open the full-size frame">'
                     f'<img src="{esc(img_src)}" alt="{esc(alt + circled)}" loading="lazy" width="{THUMB_WIDTH}"></a>'
                     f'<figcaption>{esc(label)}{original}{extra}</figcaption></figure>')
    if not cells and full_link:
        cells.append(f'<span class="muted">only the{full_link[2:]}</span>')
    return "".join(cells) or '<span class="muted">no frames saved</span>'
