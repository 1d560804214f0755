"""clp's figures of a print in Moonraker's job history (auxiliary fields).

Moonraker's `[history]` reads every registered field when a job is added and when
it finishes, and resets each at the next job's start. The component updates them
after every layer, before that layer's hold is released, so the last layer's
figures are in before the print ends. Mainsail 2.18 shows them in the job's
details dialog (History, click the job); its table columns and totals come only
from `[sensor]` history fields.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Iterable

log = logging.getLogger("clp_klipper")

PROVIDER = "clp_klipper"


@dataclass(frozen=True)
class Field:
    name: str
    desc: str
    units: str
    precision: int | None = None


FIELDS = (
    Field("layers_inspected", "Layers inspected (judged by the camera)", "layers"),
    Field("layers_corrected", "Layers ironed", "layers"),
    Field("defects_found", "Defects found at first inspection", "defects"),
    Field("defects_left", "Defects still seen after correction", "defects"),
    Field("inspection_time", "Time spent inspecting", "s", 1),
    Field("correction_time", "Time spent ironing", "s", 1),
)


def job_figures(layers: Iterable[dict]) -> dict[str, float]:
    """The fields' values from the component's per-layer entries (never None)."""
    inspected = corrected = found = left = 0
    hold_s = correct_s = 0.0
    for e in layers:
        hold_s += float(e.get("hold_s") or 0.0)
        correct_s += float(e.get("correct_s") or 0.0)
        if not e.get("judged"):
            continue
        inspected += 1
        corrected += 1 if e.get("corrected") else 0
        found += int(e.get("defects_before") or 0)
        after = e.get("defects_after")
        left += int(after if after is not None else e.get("defects_before") or 0)
    return {"layers_inspected": inspected, "layers_corrected": corrected, "defects_found": found,
            "defects_left": left, "inspection_time": round(max(0.0, hold_s - correct_s), 3),
            "correction_time": round(correct_s, 3)}


class JobFields:
    """The registered fields (a no-op where Moonraker has no [history], e.g. `clp agent`)."""

    def __init__(self, server: Any):
        self.fields: dict[str, Any] = {}
        history = server.lookup_component("history", None)
        if history is None or not hasattr(history, "register_auxiliary_field"):
            return
        try:
            from moonraker.common import HistoryFieldData
        except ImportError:                   # an older Moonraker: no auxiliary fields
            return
        for f in FIELDS:
            data = HistoryFieldData(f.name, PROVIDER, f.desc, "basic", units=f.units,
                                    reset_callback=lambda: 0, report_total=True, precision=f.precision)
            try:
                history.register_auxiliary_field(data)
            except Exception as exc:  # noqa: BLE001 - registered twice (a reload): keep going without
                log.warning("clp_klipper: history field %s not registered: %s", f.name, exc)
                continue
            self.fields[f.name] = data

    def update(self, layers: Iterable[dict]) -> None:
        if not self.fields:
            return
        for name, value in job_figures(layers).items():
            field = self.fields.get(name)
            if field is not None:
                field.tracker.update(value)
