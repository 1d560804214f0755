"""Picking a print up again after the component was away (Moonraker killed or
restarted, the agent disconnected) while the print went on.

The print's report folder is continued, not replaced: the layers it recorded
before are kept, and every layer that went by while nobody was there gets a
record of its own ("not judged", with why), so report.json shows the gap. A
report folder is taken up only when it is unfinished, for the same file, and
was started during the print that is running now.
"""
from __future__ import annotations

import json
import os
import time
from typing import Any

GAP_REASON = "no record: the clp component was not running (Moonraker or the agent away); the print went on without a hold"


def _read(path: str) -> dict | None:
    try:
        with open(path, "r", encoding="utf-8") as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return None


def unfinished_report(root: str, filename: str, print_started_wall: float, slack_s: float = 10.0) -> tuple[str, dict] | None:
    """The newest unfinished report folder of `filename` started during this print."""
    base = os.path.basename(filename)
    try:
        dirs = sorted((d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d))), reverse=True)
    except OSError:
        return None
    for d in dirs:
        rep = _read(os.path.join(root, d, "report.json"))
        if not rep or rep.get("finished") or rep.get("file") != base:
            continue
        started = _wall(rep.get("started"))
        if started is None or started < print_started_wall - slack_s:
            continue
        return os.path.join(root, d), rep
    return None


def _wall(stamp: Any) -> float | None:
    """report.json's `started` (ISO text or seconds) as epoch seconds."""
    if isinstance(stamp, (int, float)):
        return float(stamp)
    if isinstance(stamp, str):
        import datetime as dt
        try:
            t = dt.datetime.fromisoformat(stamp.replace("Z", "+00:00"))
        except ValueError:
            return None
        if t.tzinfo is None:
            return time.mktime(t.timetuple()) + t.microsecond / 1e6
        return t.timestamp()
    return None


async def prepare(comp, sess) -> None:
    """Before the session opens: continue this print's unfinished report folder, if any."""
    try:
        q = await comp.klippy_apis.query_objects({"print_stats": ["total_duration", "state"]})
        ps = q.get("print_stats", {})
    except Exception:  # noqa: BLE001 - no rejoin: a fresh report
        return
    if ps.get("state") not in ("printing", "paused"):
        return
    started = time.time() - float(ps.get("total_duration") or 0.0)
    found = unfinished_report(comp.opts.report_path, sess.filename, started)
    if found is None or os.path.abspath(found[0]) == os.path.abspath(sess.report_dir):
        if float(ps.get("total_duration") or 0.0) > 5.0:
            sess.rejoined = {"layers": [], "started": None}    # joined a print already under way
        return
    sess.report_dir, old = found
    sess.rejoined = {"layers": list(old.get("layers") or []), "started": old.get("started")}


def read_report(report_dir: str) -> dict | None:
    """A report folder's report.json as written so far (None: none yet, or unreadable)."""
    return _read(os.path.join(report_dir, "report.json"))


def adopt(sess, worker_restart: bool = False) -> None:
    """After the session opened (the controller wrote an empty report.json): put the
    earlier layers back."""
    info = getattr(sess, "rejoined", None)
    ctl = sess.controller
    if not info or ctl is None:
        return
    w = ctl.writer
    w.data["layers"] = list(info["layers"]) + w.data["layers"]
    if info.get("started"):
        w.data["started"] = info["started"]
    mark = {"at": time.strftime("%Y-%m-%dT%H:%M:%S")}
    if worker_restart:
        mark["why"] = "a new image worker (the one before died or hung)"
    w.data["rejoined"] = list((info.get("rejoined") or [])) + w.data.get("rejoined", []) + [mark]
    w.flush(force=True)


RESTORED = "the image worker stopped before writing this layer's record: restored from the component's log"


def restore_answered(sess, entries: list[dict]) -> list[int]:
    """Layers the worker before answered (the component's entries) that report.json lacks: a
    worker writes a layer's record after its answer, and this one died first. Back in, with
    the figures the component has (no inspection details); `restored` says so."""
    from ...control.controller import LayerRecord

    ctl = sess.controller
    if ctl is None:
        return []
    have = {int(l.get("index", -1)) for l in ctl.writer.data["layers"]}
    added = []
    for e in sorted(entries, key=lambda e: int(e.get("layer") or 0)):
        n = int(e.get("layer") or 0)
        if n < 1 or n in have:
            continue
        rec = LayerRecord(index=n, z=float(e.get("z") or 0.0), judged=bool(e.get("judged")),
                          defects_before=e.get("defects_before"), defects_after=e.get("defects_after"),
                          passes=int(e.get("passes") or 0), corrected=bool(e.get("corrected")),
                          escalated=bool(e.get("escalated")), skipped=e.get("skipped"), error=e.get("error"),
                          frames=list(e.get("frames") or []), at_wipe=bool(e.get("at_wipe")))
        ctl.record.append(rec)
        ctl.writer.add_layer({**rec.to_dict(), "restored": RESTORED})
        added.append(n)
    if added:
        ctl.writer.flush(force=True)
    return added


async def fill_gap(sess, layer: int) -> list[int]:
    """Records for the layers between the last one recorded and `layer` (on the worker loop)."""
    import asyncio

    from ...control.controller import LayerRecord

    ctl = sess.controller
    if ctl is None or not getattr(sess, "rejoined", None):
        return []
    seen = {int(l.get("index", -1)) for l in ctl.writer.data["layers"]} | {r.index for r in ctl.record}
    last = max(seen, default=0)
    missing = [n for n in range(last + 1, layer) if n not in seen]
    layers = getattr(sess.pf, "layers", []) or []
    for n in missing:
        z = float(layers[n - 1].z) if 1 <= n <= len(layers) else 0.0
        rec = LayerRecord(index=n, z=z, error=GAP_REASON)
        ctl.record.append(rec)
        await asyncio.to_thread(ctl.writer.add_layer, rec.to_dict())
        sess.layers.append({"layer": n, "z": round(z, 4), "outcome": "not seen", "error": GAP_REASON})
    sess.rejoined = None
    return missing
