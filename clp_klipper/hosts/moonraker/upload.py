"""Prepare on upload: G-code uploaded through Moonraker gets the layer hooks.

Moonraker 0.11's file manager moves an upload from its temporary file into
the gcodes folder (`FileManager._process_uploaded_file`) and only then reads
the file's metadata. The hook prepares the *temporary* file just before that
move: the prepared file appears in the gcodes folder in one step (nothing
half-written is ever visible there, no extra file events), Moonraker reads
the metadata of the file that will be printed, and a print requested with
the upload (`print=true`) starts after the hooks are in. The work runs in
the image worker (a child process: the G-code index needs numpy), so Moonraker's
loop keeps serving while a large file is prepared. A file that already carries the hooks is left as it is; a file
that cannot be prepared is stored unchanged and the console says why.
"""
from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from .component import ClpKlipper

log = logging.getLogger("clp_klipper")
GCODE_EXTS = (".gcode", ".g", ".gco")


def prepare_path(path: str, bed=None, calibration: str | None = None, lift: float = 1.0) -> dict[str, Any]:
    """Prepare the file at `path` in place, atomically (temp file in the same folder, os.replace).
    With the camera's `calibration` (a YAML path that exists) the wipe goes where the capture
    pose is its stroke's start; a calibration that cannot be read leaves it beside the part."""
    from ...gcode.prepare import atomic_write, prepare
    t0 = time.perf_counter()
    with open(path, "rb") as fh:
        data = fh.read()
    camera = None
    if calibration and os.path.isfile(os.path.expanduser(calibration)):
        from ...errors import ClpError
        from ...vision.camera import CameraModel
        try:
            camera = CameraModel.from_yaml(os.path.expanduser(calibration))
        except (ClpError, OSError) as exc:
            log.info("clp_klipper: wipe placed beside the part: calibration %s: %s", calibration, exc)
    res = prepare(data, bed=bed, camera=camera, lift=lift)
    if not res.already_prepared:
        atomic_write(Path(path), res.data, mode_from=Path(path))
    info = res.as_dict()
    info["seconds"] = round(time.perf_counter() - t0, 3)
    info["bytes_in"] = len(data)
    info["bytes_out"] = len(res.data)
    return info


def install_upload_hook(comp: "ClpKlipper") -> bool:
    fm = comp.file_manager
    orig = getattr(fm, "_process_uploaded_file", None)
    if orig is None or getattr(orig, "_clp_hooked", False):
        return orig is not None

    async def process_uploaded_file(upload_info: dict[str, Any]):
        try:
            if (upload_info.get("root") == "gcodes" and not upload_info.get("unzip_ufp")
                    and str(upload_info.get("ext", "")).lower() in GCODE_EXTS):
                await _prepare_upload(comp, upload_info)
        except Exception:  # noqa: BLE001 - never lose an upload over the hooks
            log.exception("clp_klipper: prepare on upload failed")
        return await orig(upload_info)

    process_uploaded_file._clp_hooked = True  # type: ignore[attr-defined]
    fm._process_uploaded_file = process_uploaded_file
    return True


async def _prepare_upload(comp: "ClpKlipper", upload_info: dict[str, Any]) -> None:
    name = upload_info.get("filename", "?")
    tmp = upload_info["tmp_file_path"]
    entry: dict[str, Any] = {"filename": name, "time": time.time()}
    try:
        opts = comp.opts
        info = await comp.pool.call("prepare", deadline=600.0, path=tmp, bed=comp.bed, calibration=opts.calibration,
                                    lift=opts.policy(check_detect=False).lift_mm)
        entry.update(info)
        if info.get("already_prepared"):
            entry["result"] = "already prepared: left unchanged"
        else:
            entry["result"] = f"prepared: hooks after {info.get('layers')} layers"
            await comp.console(f"{name}: prepared for layer inspection ({info.get('layers')} layers, {info['seconds']:.1f} s)")
    except Exception as exc:  # noqa: BLE001 - stored unchanged; the user is told
        msg = str(exc) if exc.__class__.__module__.startswith("clp_klipper") else f"{type(exc).__name__}: {exc}"
        entry["result"] = "not prepared"
        entry["error"] = msg
        await comp.fail(f"{name} was stored without the layer hooks (it prints without inspection): {msg}")
    comp.prepared = (comp.prepared + [entry])[-100:]
