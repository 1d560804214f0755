"""Which correction a layer gets, and whether its re-inspection can be skipped. Pure: the
located defects, the outline registration and the policy in; a choice with its reason out.

`correction: auto` (the default) irons locally where local ironing seals as well as
whole-layer ironing, else the whole layer:

* every defect must be located (x, y) and the outline registration measured and good: the
  paper's per-defect repair failed on calibration error, and registration is what measures it;
* each patch reaches `local_margin_mm` past its defect's edge: a disc around a hole, a
  capsule along a gap whose direction was measured (else a disc over its length); the registration error (shift, plus turn and scale over the
  defects' distance from the layer's centre) must fit in that margin less half a line width;
* a gap along a wall (at least half the layer's longer side) is the layer's extrusion failing,
  not a spot: whole-layer ironing; so is a layer under-extruded along its lines (a defect of
  kind `underextrusion`, vision/grooves.py), under `correction: local` too: it has no spot to patch;
* the local pass must cost at most `local_max_share` of the whole-layer pass: many small pores
  spread over the layer (patches that cover most of it) fail this, and whole-layer ironing is
  then about as quick and also covers what the camera missed.

The seal rule (`skip_reinspect_small`): a patch that holds a single round hole no larger than
`small_hole_mm2`, with an ironed line over it, closes; when every patch of a pass is such a
hole, the re-inspection is skipped and the layer's count after is the predicted 0.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

DEFAULT_LINE_WIDTH = 0.45
LONG_GAP_SHARE = 0.5      # auto: a gap at least this share of the layer's longer side runs along a wall: whole
GAP_ANGLE_TOL_DEG = 5.0   # a gap's measured direction may be this far off (its capsule is widened for it)


def half_extent_mm(d: dict) -> float:
    """How far a defect reaches from its centre: half a gap's length, a hole's radius."""
    if d.get("kind") == "gap":
        return 0.5 * float(d.get("length_mm") or 0.0)
    a = d.get("area_mm2")
    return math.sqrt(float(a) / math.pi) if a else 0.0


def reach_of(d: dict, margin_mm: float) -> tuple[float, tuple[float, float] | None]:
    """A defect's patch: (radius, half-axis). A hole: a disc `margin_mm` past its edge. A gap
    with a measured direction: a capsule around its line (the points within the radius of an
    axis along it), `margin_mm` past its edge every way, widened by what a direction
    `GAP_ANGLE_TOL_DEG` off would move its ends; a gap without one: a disc over its length."""
    ang = d.get("angle_deg")
    if d.get("kind") != "gap" or ang is None:
        return half_extent_mm(d) + margin_mm, None
    half_len = 0.5 * float(d.get("length_mm") or 0.0)
    half_w = 0.5 * float(d.get("width_mm") or 0.0)
    along = max(0.0, half_len - half_w)
    a = math.radians(float(ang))
    slack = half_len * math.sin(math.radians(GAP_ANGLE_TOL_DEG))
    return half_w + margin_mm + slack, (along * math.cos(a), along * math.sin(a))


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


def precheck(policy, defects: Sequence[dict], reg: dict | None, centre, line_width: float | None,
             extent_mm: float | None = None) -> dict:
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
    under = next((d for d in defects if d.get("kind") == "underextrusion"), None)
    if under is not None:
        # grooves along every line: the layer's extrusion failing, not a spot
        return {**info, "mode": "whole", "why": f"the layer is under-extruded: grooves {under.get('depth', 0):.2f} "
                f"darker than the line tops along {under.get('length_mm', 0):.0f} mm of its lines"}
    if not located:
        return {**info, "mode": "whole", "why": "no defect located"}
    if policy.correction == "local":
        return {**info, "mode": "local", "why": "correction: local"}
    if len(located) < len(defects):
        return {**info, "mode": "whole", "why": f"{len(defects) - len(located)} defect(s) not located"}
    long_gap = max((float(d.get("length_mm") or 0.0) for d in located if d.get("kind") == "gap"), default=0.0)
    if extent_mm and long_gap >= LONG_GAP_SHARE * extent_mm:
        # a wall-long gap is the layer's extrusion failing, not a spot: iron all of it
        return {**info, "mode": "whole", "why": f"a gap {long_gap:.1f} mm long, along a wall (>= "
                f"{100 * LONG_GAP_SHARE:.0f} % of the layer's {extent_mm:.1f} mm)"}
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
              start_xy: tuple[float, ...] | None = None, next_pose: tuple[float, float, float] | None = None,
              ) -> tuple[str, dict]:
    """The pass's G-code and what was chosen and why (the layer record's `corrections` entry).

    `start_xy`: where the nozzle is (x, y[, z]). `next_pose`: where the caller moves the nozzle
    after the pass (the re-inspection's capture pose): a local pass then ends its tour towards it
    and stops lifted over its last piece instead of going back to the layer's end first (the
    caller's move does that); without it the pass ends where the layer ended, like a whole one."""
    from ..gcode.iron import iron_pass
    from .steps import layer_bbox

    bb = layer_bbox(layer)
    centre = ((bb[0] + bb[2]) / 2, (bb[1] + bb[3]) / 2) if bb else None
    extent = max(bb[2] - bb[0], bb[3] - bb[1]) if bb else None
    info = precheck(policy, defects, reg, centre, pf.line_width, extent)
    kw = dict(flow=policy.flow, speed=policy.speed, excluded=excluded, bed=bed)
    if info["mode"] == "local":
        located = [d for d in defects if d.get("x_mm") is not None and d.get("y_mm") is not None]
        pts = [(d["x_mm"], d["y_mm"]) for d in located]
        shapes = [reach_of(d, policy.local_margin_mm) for d in located]
        radii = [r for r, _ in shapes]
        axes = [ax for _, ax in shapes]
        start = tuple(start_xy[:2]) if start_xy is not None else None
        start_z = float(start_xy[2]) if start_xy is not None and len(start_xy) > 2 and start_xy[2] is not None else None
        leave = dict(leave="lifted", end_xy=tuple(next_pose[:2]), leave_z=float(next_pose[2])) if next_pose is not None else {}
        res = iron_pass(pf, layer.index, points=pts, margin=policy.local_margin_mm, radii=radii, axes=axes,
                        merge_mm=policy.local_merge_mm, start_xy=start, start_z=start_z, lift=policy.local_hop_mm,
                        **leave, **kw)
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
