"""Which correction a layer gets, and whether its re-inspection can be skipped. Pure: the
located defects, the outline registration and the policy in; a choice with its reason out.

`correction: auto` (the default) irons locally where local ironing seals as well as
whole-layer ironing, else the whole layer:

* every defect must be located (x, y) and the outline registration measured and good: the
  paper's per-defect repair failed on calibration error, and registration is what measures it;
* each patch reaches `local_margin_mm` past its defect's edge (a hole's radius, half a gap's
  length, from its centre); the registration error (shift, plus turn and scale over the
  defects' distance from the layer's centre) must fit in that margin less half a line width;
* the local pass must cost at most `local_max_share` of the whole-layer pass: a gap along a
  whole wall (its patch is as long as the wall) and many small pores spread over the layer
  (patches that cover most of it) fail this, and whole-layer ironing is then about as quick
  and also covers what the camera missed.

The seal rule (`skip_reinspect_small`): a patch that holds a single round hole no larger than
`small_hole_mm2`, with an ironed line over it, closes; when every patch of a pass is such a
hole, the re-inspection is skipped and the layer's count after is the predicted 0.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

DEFAULT_LINE_WIDTH = 0.45


def half_extent_mm(d: dict) -> float:
    """How far a defect reaches from its centre: half a gap's length, a hole's radius."""
    if d.get("kind") == "gap":
        return 0.5 * float(d.get("length_mm") or 0.0)
    a = d.get("area_mm2")
    return math.sqrt(float(a) / math.pi) if a else 0.0


def registration_error_mm(reg: dict | None, defects: Sequence[dict], centre: tuple[float, float] | None) -> float | None:
    """The registration's correction at the farthest defect (mm), or None when not measured / a poor fit."""
    if not reg or not reg.get("ok", False):
        return None
    shift = float(reg.get("shift_mm", math.hypot(reg.get("dx_mm", 0.0), reg.get("dy_mm", 0.0))))
    r = 0.0
    if centre is not None:
        r = max((math.hypot(d["x_mm"] - centre[0], d["y_mm"] - centre[1]) for d in defects if d.get("x_mm") is not None),
                default=0.0)
    turn = abs(math.radians(float(reg.get("deg", 0.0) or 0.0))) * r
    scale = abs(float(reg.get("scale", 1.0) or 1.0) - 1.0) * r
    return shift + turn + scale


def precheck(policy, defects: Sequence[dict], reg: dict | None, centre, line_width: float | None) -> dict:
    """The choice before any G-code is made: {"mode": "whole"|"local", "why", ...}; a "local"
    from `auto` is provisional (the cost share is checked on the planned pass)."""
    lw = line_width or DEFAULT_LINE_WIDTH
    info: dict[str, Any] = {"policy": policy.correction}
    located = [d for d in defects if d.get("x_mm") is not None and d.get("y_mm") is not None]
    err = registration_error_mm(reg, located, centre)
    # Each patch reaches local_margin_mm past its defect's edge: the positions may be off by what
    # is left of that once the ironed line's own half-width is taken off.
    allowed = policy.local_margin_mm - 0.5 * lw
    info["registration_mm"] = None if err is None else round(err, 3)
    info["allowed_mm"] = round(allowed, 3)
    if policy.correction == "whole":
        return {**info, "mode": "whole", "why": "correction: whole"}
    if not located:
        return {**info, "mode": "whole", "why": "no defect located"}
    if policy.correction == "local":
        return {**info, "mode": "local", "why": "correction: local"}
    if len(located) < len(defects):
        return {**info, "mode": "whole", "why": f"{len(defects) - len(located)} defect(s) not located"}
    if err is None:
        return {**info, "mode": "whole", "why": "no good outline registration: defect positions not trusted"}
    if err > allowed:
        return {**info, "mode": "whole", "why": f"registration error {err:.2f} mm > {allowed:.2f} mm the "
                f"{policy.local_margin_mm:g} mm margin allows"}
    return {**info, "mode": "local", "why": f"registration error {err:.2f} mm <= {allowed:.2f} mm allowed"}


def share_check(policy, info: dict, local_time_s: float, whole_time_s: float) -> dict:
    """`auto`: keep local only when it costs at most local_max_share of the whole-layer pass."""
    share = local_time_s / whole_time_s if whole_time_s > 0 else 1.0
    info = {**info, "share": round(share, 3)}
    if policy.correction == "auto" and share > policy.local_max_share:
        info.update(mode="whole", why=f"local pass {100 * share:.0f} % of the whole layer's > "
                    f"{100 * policy.local_max_share:.0f} %: the patches cover most of it (a long gap, or defects spread over it)")
    return info


def closes(d: dict, clearance_mm: float | None, policy, line_width: float | None) -> bool:
    """The seal rule: a small round hole with an ironed line over it closes."""
    if d.get("kind") == "gap" or clearance_mm is None:
        return False
    a = d.get("area_mm2")
    if a is None or float(a) > policy.small_hole_mm2:
        return False
    return clearance_mm <= max(0.5 * (line_width or DEFAULT_LINE_WIDTH), half_extent_mm(d))


def skip_reinspect(policy, info: dict, defects: Sequence[dict], line_width: float | None) -> str | None:
    """Why the re-inspection after this pass can be skipped (None: it cannot)."""
    if not policy.skip_reinspect_small or info.get("mode") != "local":
        return None
    patches, clear = info.get("patches_points") or [], info.get("clearance_mm") or []
    located = [d for d in defects if d.get("x_mm") is not None and d.get("y_mm") is not None]
    if not patches or len(located) != len(defects) or sum(len(p) for p in patches) != len(located):
        return None
    for p in patches:
        if len(p) != 1 or p[0] >= len(clear) or not closes(located[p[0]], clear[p[0]], policy, line_width):
            return None
    return (f"{len(patches)} patch(es), each a single hole <= {policy.small_hole_mm2:g} mm2 under an ironed line: "
            "the seal rule closes them")


def plan_pass(pf, layer, policy, defects: Sequence[dict], reg: dict | None, excluded, bed,
              start_xy: tuple[float, float] | None = None) -> tuple[str, dict]:
    """The pass's G-code and what was chosen and why (the layer record's `corrections` entry)."""
    from ..gcode.iron import iron_pass
    from .steps import layer_bbox

    bb = layer_bbox(layer)
    centre = ((bb[0] + bb[2]) / 2, (bb[1] + bb[3]) / 2) if bb else None
    info = precheck(policy, defects, reg, centre, pf.line_width)
    kw = dict(flow=policy.flow, speed=policy.speed, excluded=excluded, bed=bed)
    if info["mode"] == "local":
        located = [d for d in defects if d.get("x_mm") is not None and d.get("y_mm") is not None]
        pts = [(d["x_mm"], d["y_mm"]) for d in located]
        radii = [half_extent_mm(d) + policy.local_margin_mm for d in located]
        res = iron_pass(pf, layer.index, points=pts, margin=policy.local_margin_mm, radii=radii,
                        merge_mm=policy.local_merge_mm, start_xy=start_xy, **kw)
        if res.empty and policy.correction == "auto":
            info.update(mode="whole", why="no toolpath within the margin of the defects")
        elif policy.correction == "auto":
            info = share_check(policy, info, res.time_s, res.whole_time_s)
        if info["mode"] == "local":
            info.update(patches=len(res.patches), patches_points=res.patches, hops=res.hops, travels=res.travels,
                        tour_mm=res.tour_mm, input_tour_mm=res.input_tour_mm, clearance_mm=res.clearance_mm,
                        time_est_s=round(res.time_s, 3))
            return res.gcode, info
    res = iron_pass(pf, layer.index, **kw)
    info.update(hops=res.hops, time_est_s=round(res.time_s, 3))
    return res.gcode, info
