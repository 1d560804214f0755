"""`clp prepare`: put the layer hooks into a print file.

After the last line of every printed layer it inserts

    CAPTURE_LAYER LAYER=<n> Z=<z> XMIN=<> YMIN=<> XMAX=<> YMAX=<>
    WIPE_Z LAYER=<n> Z=<z> HEIGHT=<h> X=<> Y=<> SIZE=<> WIDTH=<> E_PER_MM=<> F=<> ...

(every value the macros need, nothing looked up at print time) and marks the
file near the top with `; clp-klipper prepared <version>`. Only lines are
inserted: every original line stays, byte for byte and in order. A file that
carries the mark is returned unchanged, so preparing twice changes nothing.

When the file labels its objects the wipe becomes an object of its own
(`clp_wipe`), and an object section that is open at the hook is closed
before it and reopened after it, so excluding a part never swallows the
capture and excluding the wipe never swallows a part.
"""
from __future__ import annotations

import os
import re
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from .. import __version__
from ..errors import ClpError, GcodeError
from .iron import line_at, rfind_bytes, label_scheme, object_label
from .lineparse import fmt, parse_line
from .model import PrintFile
from .source import check_path, read_gcode, refuse_gzip_write
from .wipe import WIPE_OBJECT, WipePlan, plan_wipe, wipe_line, wipe_params

MARK = b"; clp-klipper prepared"
_UMASK = os.umask(0o022)   # read once at import (os.umask can only be read by setting it)
os.umask(_UMASK)
HOOKS = ("CAPTURE_LAYER", "WIPE_Z")
PLACEMENT = "; clp wipe: "   # the line after the mark: where the wipe went and, when not at the capture pose, why


def placement_line(data) -> str | None:
    """The wipe's placement as `clp prepare` wrote it (None for a file prepared before it said)."""
    head = bytes(data[:65536])
    i = head.find(b"\n" + PLACEMENT.encode())
    if i < 0:
        return None
    j = head.find(b"\n", i + 1)
    return head[i + 1 + len(PLACEMENT):j if j > 0 else len(head)].decode("utf-8", "replace").strip()


@dataclass
class PrepareResult:
    data: bytes
    already_prepared: bool
    layers: int = 0                  # layers that got hooks
    plan: WipePlan | None = None
    scheme: str | None = None        # object labels the file uses (and the wipe joined)
    inserted_lines: int = 0
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"already_prepared": self.already_prepared, "layers": self.layers, "inserted_lines": self.inserted_lines,
                "object_labels": self.scheme, "wipe": self.plan.as_dict() if self.plan else None,
                "warnings": self.warnings}


def is_prepared(data) -> bool:
    head = bytes(data[:65536])
    return head.startswith(MARK) or (b"\n" + MARK) in head


def _index(data: bytes) -> PrintFile:
    from .index import index_bytes  # the one-pass layer index

    return index_bytes(data)


def _open_object_line(data, pos: int, scheme: str | None) -> str | None:
    """The label line that opened the object section still open at byte `pos` (None when none is open)."""
    needles = {"klipper": (b"\nEXCLUDE_OBJECT_START", b"\nEXCLUDE_OBJECT_END"),
               "prusa": (b"\n; printing object ", b"\n; stop printing object"),
               "m486": (b"\nM486 S",),
               "cura": (b"\n;MESH:",)}.get(scheme or "", ())
    best = max((rfind_bytes(data, n, pos) for n in needles), default=-1)
    if best < 0:
        return None
    line = line_at(data, best + 1).rstrip("\r")
    is_label, obj = object_label(line, scheme)
    return line.strip() if is_label and obj is not None else None


def _wrap(scheme: str | None, open_line: str | None, m486_id: int | None, m486_named: bool) -> tuple[list[str], list[str], list[str]]:
    """(before CAPTURE_LAYER, around-WIPE_Z opening, after WIPE_Z) label lines for one hook."""
    before: list[str] = []
    wipe_open: list[str] = []
    after: list[str] = []
    if scheme == "klipper":
        if open_line:
            before.append("EXCLUDE_OBJECT_END NAME=" + (parse_line(open_line).param("NAME") or ""))
        wipe_open.append(f"EXCLUDE_OBJECT_START NAME={WIPE_OBJECT}")
        after.append(f"EXCLUDE_OBJECT_END NAME={WIPE_OBJECT}")
        if open_line:
            after.append(open_line)
    elif scheme == "prusa":
        if open_line:
            before.append("; stop printing object " + open_line[len("; printing object "):])
        wipe_open.append(f"; printing object {WIPE_OBJECT}")
        after.append(f"; stop printing object {WIPE_OBJECT}")
        if open_line:
            after.append(open_line)
    elif scheme == "m486":
        if open_line:
            before.append("M486 S-1")
        wipe_open.append(f"M486 S{m486_id}" + (f' A"{WIPE_OBJECT}"' if m486_named else ""))
        after.append("M486 S-1")
        if open_line:
            after.append("M486 S" + str(int(parse_line(open_line).get("S"))))
    elif scheme == "cura":
        wipe_open.append(f";MESH:{WIPE_OBJECT}")
        after.append(open_line if open_line else ";MESH:NONMESH")
    return before, wipe_open, after


def _define_line(plan: WipePlan) -> str:
    x0, y0, x1, y1 = plan.bbox
    poly = ",".join(f"[{fmt(x)},{fmt(y)}]" for x, y in plan.polygon())
    return (f"EXCLUDE_OBJECT_DEFINE NAME={WIPE_OBJECT} CENTER={fmt((x0 + x1) / 2)},{fmt((y0 + y1) / 2)} "
            f"POLYGON=[{poly}]")


def prepare(data_or_pf, wipe_size: float = 20.0, clearance: float = 5.0, bed=None,
            wipe_speed: float | None = None, camera=None, lift: float = 1.0) -> PrepareResult:
    """Insert the hooks (see the module doc); returns the new bytes and a summary.
    `camera` (the head camera's CameraModel) and `lift` (the capture's height above the layer)
    place the wipe where the capture pose is its stroke's start (gcode.wipe.plan_wipe)."""
    if isinstance(data_or_pf, PrintFile):
        pf = data_or_pf
        data = bytes(pf.data)
    else:
        data = bytes(data_or_pf)
        pf = None
    if is_prepared(data) or (pf is not None and pf.prepared):
        return PrepareResult(data, True)
    for hook in HOOKS:
        m = re.search(rb"(?m)^\s*" + hook.encode() + rb"\b", data)
        if m:
            line = data.count(b"\n", 0, m.start()) + 1
            raise GcodeError(f"the file already calls {hook} but has no '{MARK.decode()}' mark (from the slicer's "
                             f"layer-change G-code?): remove those lines and prepare again", line=line)
    if pf is None:
        pf = _index(data)
    layers = [l for l in pf.layers if l.bbox is not None]
    if not layers:
        raise GcodeError("the file has no printed layers: nothing to prepare", path=pf.path)
    pf.refuse_placeholders(layers, "the layer hooks (CAPTURE_LAYER, WIPE_Z)")
    plan = plan_wipe(pf, size=wipe_size, clearance=clearance, bed=bed, speed=wipe_speed, camera=camera, lift=lift)
    eol = "\r\n" if b"\r\n" in data[:4096] else "\n"
    scheme = label_scheme(data)
    m486_id, m486_named = None, False
    if scheme == "m486":
        ids = [int(v) for v in re.findall(rb"(?m)^M486\s+S(-?\d+)", data)]
        m486_id = max([i for i in ids if i >= 0], default=-1) + 1
        m486_named = re.search(rb"(?m)^M486[^\n;]*A", data) is not None
    inserts: list[tuple[int, str]] = []
    for lay in layers:
        if not lay.end_state.absolute_xyz:
            raise GcodeError(f"layer {lay.index} ends in relative XYZ (G91): WIPE_Z cannot return to the print's "
                             "position; slice with absolute coordinates", line=lay.line_end, path=pf.path)
        x0, y0, x1, y1 = lay.bbox
        open_line = _open_object_line(data, lay.byte_end, scheme)
        before, wipe_open, after = _wrap(scheme, open_line, m486_id, m486_named)
        capture = (f"CAPTURE_LAYER LAYER={lay.index} Z={fmt(lay.z, 4)} XMIN={fmt(x0)} YMIN={fmt(y0)} "
                   f"XMAX={fmt(x1)} YMAX={fmt(y1)}")
        wipe = wipe_line(wipe_params(plan, lay.index, lay.z, lay.height, lay.end_state))
        lines = before + [capture] + wipe_open + [wipe] + after
        pos = lay.byte_end
        prefix = eol if pos > 0 and data[pos - 1:pos] != b"\n" else ""
        inserts.append((pos, prefix + eol.join(lines) + eol))
    # The mark goes near the top (after a first comment line, which slicers and hosts read as the producer).
    first_nl = data.find(b"\n")
    top = first_nl + 1 if data.startswith(b";") and first_nl >= 0 else 0
    inserts.append((top, f"{MARK.decode()} {__version__}" + eol + f"{PLACEMENT}{plan.placement()}" + eol))
    if scheme == "klipper":
        defs = [m.end() for m in re.finditer(rb"(?m)^EXCLUDE_OBJECT_DEFINE[^\n]*\n", data)]
        if defs:
            inserts.append((defs[-1], _define_line(plan) + eol))
    inserts.sort(key=lambda t: t[0])  # stable: the mark before a hook at the same offset
    out: list[bytes] = []
    last = 0
    for pos, text in inserts:
        out.append(data[last:pos])
        out.append(text.encode())
        last = pos
    out.append(data[last:])
    n_lines = sum(t.count(eol) for _, t in inserts)
    return PrepareResult(b"".join(out), False, len(layers), plan, scheme, n_lines, list(pf.warnings))


def prepare_bytes(data_or_pf, **kw) -> bytes:
    return prepare(data_or_pf, **kw).data


def atomic_write(path, data: bytes, mode_from: Path | None = None) -> None:
    """Write via a temp file in the same folder, fsync and os.replace: readers see the old or the new file,
    never half, and a crash leaves no truncated file. The one implementation for the project's writes."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=str(path.parent))
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if mode_from is not None and Path(mode_from).exists():
            shutil.copymode(mode_from, tmp)
        elif path.exists():
            shutil.copymode(path, tmp)
        else:   # a new file gets the usual permissions, not mkstemp's 0600
            os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def prepare_file(in_path, out_path=None, keep_original: bool = True, **kw) -> PrepareResult:
    """Prepare a file: to `out_path`, or in place (the original kept as FILE.orig unless keep_original=False)."""
    src = Path(in_path)
    check_path(str(src))
    in_place = out_path is None or Path(out_path).resolve() == src.resolve()
    if in_place:
        refuse_gzip_write(src)
    try:
        data = bytes(read_gcode(src))
    except OSError as exc:
        raise ClpError(f"{src}: cannot read ({exc.strerror})") from None
    try:
        res = prepare(data, **kw)
    except GcodeError as exc:
        if exc.path is None:
            raise ClpError(f"{src}: {exc}") from None
        raise
    try:
        if out_path is not None:
            dst = Path(out_path)
            if dst.resolve() == src.resolve():
                out_path = None
            else:
                atomic_write(dst, res.data, mode_from=src)
                return res
        if res.already_prepared:
            return res
        if keep_original:
            atomic_write(src.with_name(src.name + ".orig"), data, mode_from=src)
        atomic_write(src, res.data, mode_from=src)
    except OSError as exc:
        raise ClpError(f"cannot write {exc.filename or out_path or src}: {exc.strerror}") from None
    return res
