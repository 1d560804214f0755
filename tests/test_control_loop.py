"""The closed loop on the simulator: real bundled PrusaSlicer bellows files, the real G-code
index, ironing rewrite, renderer and detector. Only the printer and the camera are simulated
(no hardware here): the simulated printer executes the controller's G-code logically and the
simulated camera renders the layer from where that printer is."""
from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest

from clp_klipper.control.policy import Policy
from clp_klipper.gcode.index import index_file
from clp_klipper.hosts.sim import PRESETS, public, simulate

HEIGHT = {"good": 0.1, "medium": 0.2, "poor": 0.3}
# a few layers above the first ones (past the bed adhesion layers), enough to see corrections
SPAN = {"good": range(20, 32), "medium": range(10, 22), "poor": range(6, 18)}


@pytest.fixture(scope="module")
def pfs(bundled_bellow):
    return {name: index_file(bundled_bellow(h)) for name, h in HEIGHT.items()}


def _run(pf, preset, mode="closed", **kw):
    kw.setdefault("layers", SPAN[preset])
    kw.setdefault("seed", 3)
    return simulate(pf, preset_name=preset, mode=mode, **kw)


@pytest.mark.parametrize("preset", list(PRESETS))
def test_loop_on_every_preset(pfs, preset):
    pf = pfs[preset]
    pol = Policy()
    res = _run(pf, preset, policy=pol)
    recs = res["_objects"]["records"]
    printer = res["_objects"]["printer"]
    # every layer inspected and judged
    assert len(recs) == len(SPAN[preset]) == res["inspected"]
    assert all(r.judged and r.error is None for r in recs)
    # only layers over the threshold corrected; each pass re-inspected; no more passes than allowed
    for r in recs:
        assert r.corrected == (r.defects_before >= pol.threshold)
        # every pass re-inspected, unless the seal rule skipped it (then the count after is its prediction)
        assert len(r.inspections) == r.passes + 1 - (1 if r.defects_after_predicted else 0)
        assert r.passes <= pol.max_passes
        if r.corrected and r.passes < pol.max_passes:
            assert r.defects_after < pol.threshold      # stopped because the layer came out clean enough
        if r.corrected:
            assert r.durations_s["correct"] > 0
    assert res["corrected_layers"] >= 1, "the seed gives this span at least one layer to correct"
    assert len(printer.corrections) == res["passes"] == sum(r.passes for r in recs)
    assert {c["layer"] for c in printer.corrections} == {r.index for r in recs if r.corrected}
    # the machine stays safe: inside the bed, never below the layer, no diagonal moves down
    assert printer.violations == []
    # closed loop leaves fewer defects than open loop on the same seed
    opn = _run(pf, preset, mode="open")
    assert opn["defects_injected"] == res["defects_injected"] > 0
    assert res["defects_remaining"] < opn["defects_remaining"] == opn["defects_injected"]
    assert res["time_closed_loop_s"] > opn["time_closed_loop_s"] == opn["time_open_loop_s"]


def test_ironing_pass_takes_about_one_over_speed_of_the_layer(pfs):
    pf = pfs["medium"]
    res = _run(pf, "medium", policy=Policy.from_dict({"max_passes": 1, "correction": "whole"}))
    recs = [r for r in res["_objects"]["records"] if r.corrected]
    assert recs
    for r in recs:
        ratio = r.durations_s["correct"] / pf.layer(r.index).time_s
        assert 1.2 < ratio < 2.4, ratio   # 1 / 0.6 = 1.67, plus hops between pieces


def test_same_seed_same_print_different_seed_different(pfs):
    few = range(6, 12)
    a = public(_run(pfs["poor"], "poor", layers=few))
    b = public(_run(pfs["poor"], "poor", layers=few))
    c = public(_run(pfs["poor"], "poor", layers=few, seed=4))
    for k in ("defects_injected", "defects_detected", "defects_remaining", "corrected_layers", "passes", "time_open_loop_s"):
        assert a[k] == b[k], k
    assert (a["defects_injected"], a["defects_remaining"]) != (c["defects_injected"], c["defects_remaining"])


def test_shadow_mode_never_corrects(pfs):
    res = _run(pfs["poor"], "poor", mode="shadow")
    recs = res["_objects"]["records"]
    printer = res["_objects"]["printer"]
    assert any(r.would_correct for r in recs), "the span must have layers over the threshold"
    assert res["corrected_layers"] == res["passes"] == res["corrections_sent"] == 0
    assert printer.corrections == []
    assert res["defects_remaining"] == res["defects_injected"]
    assert all(r.judged and len(r.inspections) == 1 for r in recs)


def test_camera_faults_leave_layers_not_judged_and_the_print_completes(pfs):
    pf = pfs["medium"]
    span = list(SPAN["medium"])
    faults = {span[1]: "none", span[3]: "black", span[5]: "timeout", span[7]: "small", span[9]: "error"}
    pol = Policy.from_dict({"capture_timeout_s": 3.0})   # the simulated camera renders within it, even on a busy machine
    res = _run(pf, "medium", policy=pol, camera_faults=faults)
    recs = {r.index: r for r in res["_objects"]["records"]}
    assert sorted(recs) == span                      # every layer handled: the print went on
    for idx, kind in faults.items():
        r = recs[idx]
        assert not r.judged and r.defects_before is None and not r.corrected and r.release, (kind, r)
        assert r.error, kind
    assert "timed out" in recs[span[5]].error
    assert all(r.judged for i, r in recs.items() if i not in faults)
    assert res["not_judged"] == len(faults)
    assert res["_objects"]["printer"].violations == []
    # the nozzle went back after the failed capture (the return move was sent)
    printer = res["_objects"]["printer"]
    assert tuple(printer.m.pos[:2]) == pytest.approx((pf.layer(span[-1]).end_state.x, pf.layer(span[-1]).end_state.y))


def test_printer_error_on_a_layer_is_recorded_and_the_print_goes_on(pfs):
    span = list(SPAN["poor"])
    res = _run(pfs["poor"], "poor", printer_faults={span[2]: "error"})
    recs = {r.index: r for r in res["_objects"]["records"]}
    assert sorted(recs) == span
    assert not recs[span[2]].judged and "simulated printer error" in recs[span[2]].error and recs[span[2]].release
    assert sum(r.judged for r in recs.values()) == len(span) - 1


def test_disabling_mid_print_stops_corrections_from_the_next_layer(pfs):
    span = list(SPAN["poor"])
    cut = span[6]
    res = _run(pfs["poor"], "poor", disable_at=cut)
    recs = {r.index: r for r in res["_objects"]["records"]}
    printer = res["_objects"]["printer"]
    assert any(r.corrected for i, r in recs.items() if i < cut)
    assert all(r.skipped == "disabled" and not r.corrected and not r.inspections for i, r in recs.items() if i >= cut)
    assert all(c["layer"] < cut for c in printer.corrections)


def test_set_enabled_during_a_layer_takes_effect_at_the_next(pfs):
    import asyncio
    from clp_klipper.control.controller import Controller
    from clp_klipper.control.ports import LayerContext
    from clp_klipper.hosts.sim import DefectModel, SimCamera, SimPrinter, sim_camera_model, PRESETS

    pf = pfs["poor"]
    span = list(SPAN["poor"])[:3]
    model = DefectModel(pf, PRESETS["poor"], seed=3)
    printer = SimPrinter(pf, model)
    cal = sim_camera_model(pf)
    ctl = Controller(pf, printer, SimCamera(printer, cal), cal, Policy.from_dict({"threshold": 1}))

    class Toggling:
        async def capture(self, after, timeout):      # the user clicks CLP_DISABLE while the layer is inspected
            ctl.set_enabled(False)
            return await SimCamera(printer, cal).capture(after, timeout)

    ctl.camera = Toggling()

    async def go():
        out = []
        for i in span:
            printer.print_layer(pf.layer(i))
            out.append(await ctl.handle_layer(LayerContext(i, pf.layer(i).z)))
        return out
    recs = asyncio.run(go())
    assert recs[0].judged and not recs[0].skipped     # the layer that was running finished as it started
    assert all(r.skipped == "disabled" for r in recs[1:])
    assert ctl.enabled is False


def test_escalation_pause_hands_over_and_nothing_resumes(pfs):
    pol = Policy.from_dict({"escalation": "pause", "max_passes": 1, "threshold": 1})
    res = _run(pfs["poor"], "poor", policy=pol)
    recs = res["_objects"]["records"]
    printer = res["_objects"]["printer"]
    last = recs[-1]
    assert last.escalated and last.escalation == "pause" and last.release is False and last.error is None
    # it went back to where the print was before handing over, and sent nothing after
    end = pfs["poor"].layer(last.index).end_state
    assert tuple(printer.m.pos) == pytest.approx((end.x, end.y, end.z))
    assert len(printer.handed_over) == 1 and "still has" in printer.handed_over[0]
    assert printer.status == "paused" and printer.resumes == 0
    assert res["handed_to_user_at_layer"] == last.index
    assert len(recs) < len(SPAN["poor"])             # no further layer was printed by itself
    assert all(not r.escalated for r in recs[:-1])


def test_escalation_notify_tells_the_user_and_goes_on(pfs):
    pol = Policy.from_dict({"escalation": "notify", "max_passes": 1, "threshold": 1})
    res = _run(pfs["poor"], "poor", policy=pol)
    recs = res["_objects"]["records"]
    printer = res["_objects"]["printer"]
    assert len(recs) == len(SPAN["poor"])
    esc = [r for r in recs if r.escalated]
    assert esc and len(printer.notices) == len(esc) and printer.handed_over == []
    assert all(r.release for r in recs)


def test_local_correction_irons_less_than_the_whole_layer(pfs):
    few = range(6, 12)
    whole = _run(pfs["poor"], "poor", layers=few, policy=Policy.from_dict({"max_passes": 1, "correction": "whole"}))
    local = _run(pfs["poor"], "poor", layers=few,
                 policy=Policy.from_dict({"max_passes": 1, "correction": "local", "local_margin_mm": 2.0}))
    pw = {c["layer"]: c for c in whole["_objects"]["printer"].corrections}
    pl = {c["layer"]: c for c in local["_objects"]["printer"].corrections}
    common = sorted(set(pw) & set(pl))
    assert common
    for i in common:
        assert pl[i]["segments"] < pw[i]["segments"]
        assert pl[i]["time_s"] < pw[i]["time_s"]


def test_report_folder(pfs, tmp_path):
    out = tmp_path / "rep"
    res = _run(pfs["poor"], "poor", report_dir=str(out))
    rep = json.loads((out / "report.json").read_text())
    assert rep["file"] and rep["started"] and rep["finished"] and rep["settings"]["threshold"] == 3
    assert rep["settings"]["preset"] == "poor" and rep["settings"]["calibration"] == "camera.yaml"
    assert (out / "camera.yaml").exists() and rep["outline"]
    assert len(rep["layers"]) == len(SPAN["poor"])
    keys = {"index", "z", "judged", "defects_before", "passes", "defects_after", "corrected", "escalated", "frames",
            "durations_s", "added_time_s", "inspections", "captures"}
    for lay in rep["layers"]:
        assert keys <= set(lay)
        assert set(lay["durations_s"]) == {"move", "settle", "capture", "detect", "correct"}
        assert len(lay["inspections"]) == lay["passes"] + 1
        for ins in lay["inspections"]:
            assert ins["count"] == len(ins["defects"])
            for d in ins["defects"]:
                assert {"x_mm", "y_mm", "area_mm2"} <= set(d)
        for name in lay["frames"]:
            img = cv2.imread(str(out / name))
            assert img is not None and img.size > 0
        full = [f for f in lay["frames"] if f.endswith("_full.jpg")]
        assert bool(full) == (lay["defects_before"] >= 3)          # full frames only where flagged
        for cap in lay["captures"]:
            if cap["roi"] is not None:
                x0, y0, x1, y1 = cap["roi"]
                assert cv2.imread(str(out / cap["frame"])).shape[:2] == (y1 - y0, x1 - x0)
    s = rep["summary"]
    assert s["layers"] == len(SPAN["poor"]) and s["inspected"] == len(SPAN["poor"])
    assert s["corrected_layers"] == res["corrected_layers"] and s["time_overhead_pct"] > 0
    assert s["defects_remaining"] == sum(l["defects_after"] for l in rep["layers"])
    assert not [f for f in os.listdir(out) if ".tmp" in f]       # atomic writes leave no temporaries
    if os.path.exists(os.path.join(os.path.dirname(__file__), "..", "clp_klipper", "report", "page.py")):
        assert (out / "report.html").exists()


def test_inspection_figures_are_recorded(pfs):
    res = _run(pfs["medium"], "medium")
    assert 0.3 < res["inspection_s_per_layer"] < 3.0
    recs = res["_objects"]["records"]
    for r in recs:
        d = r.durations_s
        assert d["move"] > 0 and d["settle"] == pytest.approx(0.2 * len(r.inspections)) and d["capture"] > 0
        assert r.controller_ms >= 0


def test_a_layer_larger_than_the_frame_is_inspected_in_tiles(pfs, tmp_path):
    from clp_klipper.vision.camera import CameraModel, look_down_T_CN

    f = 25.0 * 56.0   # 25 px/mm, but a sensor too small for the part: ~26 x 17 mm on the layer
    small = CameraModel((640, 420), np.array([[f, 0, 320.0], [0, f, 210.0], [0, 0, 1]]), np.zeros(5),
                        look_down_T_CN((0.0, -40.0, 55.0)))
    few = range(6, 10)
    tiled = _run(pfs["poor"], "poor", layers=few, calibration=small, report_dir=str(tmp_path / "t"))
    whole = _run(pfs["poor"], "poor", layers=few)
    for rt, rw in zip(tiled["_objects"]["records"], whole["_objects"]["records"]):
        assert rt.judged and rt.error is None
        assert rt.defects_before == rw.defects_before      # each defect counted once across the tiles
        views = {tuple(c["pose"]) for c in rt.captures if c["pass"] == 0}
        assert len(views) >= 2
        assert all((tmp_path / "t" / name).exists() for name in rt.frames)
    assert tiled["violations"] == 0


def test_a_host_that_moved_and_settled_already(pfs):
    """Klipper's CAPTURE_LAYER moves to the capture pose and settles before handing over
    (`at_pose`, `settled`): the controller captures where the nozzle is, moves only to
    re-inspect after ironing, and leaves the nozzle where the host put it."""
    import asyncio
    from clp_klipper.control.controller import Controller
    from clp_klipper.control.ports import LayerContext
    from clp_klipper.control.steps import capture_pose
    from clp_klipper.hosts.sim import DefectModel, SimCamera, SimPrinter, sim_camera_model, PRESETS

    pf = pfs["poor"]
    printer = SimPrinter(pf, DefectModel(pf, PRESETS["poor"], seed=3))
    cal = sim_camera_model(pf)
    ctl = Controller(pf, printer, SimCamera(printer, cal), cal, Policy())

    async def go():
        out = []
        for i in SPAN["poor"][:6]:
            lay = pf.layer(i)
            printer.print_layer(lay)
            pose = capture_pose(lay, cal, printer.bed, ctl.policy.lift_mm)
            printer.m.pos = list(pose)                       # the host's macro moved there
            n_sent = len(printer.sent)
            rec = await ctl.handle_layer(LayerContext(i, lay.z, extra={"at_pose": True, "settled": True}))
            out.append((rec, printer.sent[n_sent:], tuple(printer.m.pos), pose))
            printer.m.set_state(lay.end_state)               # the host's RESTORE_GCODE_STATE MOVE=1
        return out
    results = asyncio.run(go())
    assert any(r.corrected for r, *_ in results) and any(not r.corrected for r, *_ in results)
    for rec, sent, pos, pose in results:
        assert rec.judged and rec.error is None
        assert pos == pytest.approx(pose, abs=1e-3)          # left where the host put it
        if not rec.corrected:
            assert sent == [] and rec.durations_s["move"] == 0 and rec.durations_s["settle"] == 0
        else:
            assert rec.durations_s["move"] > 0 and len(rec.inspections) == rec.passes + 1


def test_frames_flagged_keeps_only_layers_over_the_threshold_and_disabled_inspects_nothing(pfs, tmp_path):
    out = tmp_path / "f"
    res = _run(pfs["poor"], "poor", layers=range(6, 12), report_dir=str(out), policy=Policy.from_dict({"frames": "flagged"}))
    recs = res["_objects"]["records"]
    assert any(r.would_correct for r in recs) and any(not r.would_correct for r in recs)
    for r in recs:
        assert bool(r.frames) == r.would_correct
    off = _run(pfs["poor"], "poor", layers=range(6, 9), policy=Policy.from_dict({"enabled": False}))
    assert all(r.skipped == "disabled" for r in off["_objects"]["records"])
    assert off["inspected"] == 0 and off["_objects"]["printer"].sent == [] and off["_objects"]["camera"].captures == 0


def test_deferred_frames_named_in_the_hold_written_after(pfs, tmp_path):
    """A host that saves the frames after the layer's answer (the image worker): the record
    names the same frames as when they are written at once; the files appear only with
    write_frames(), each a readable JPEG with the crop the record says."""
    import asyncio
    from clp_klipper.control.controller import Controller
    from clp_klipper.control.ports import LayerContext
    from clp_klipper.hosts.sim import DefectModel, SimCamera, SimPrinter, sim_camera_model, PRESETS

    pf = pfs["poor"]
    span = list(SPAN["poor"])[:3]

    def run(out, defer):
        model = DefectModel(pf, PRESETS["poor"], seed=3)
        printer = SimPrinter(pf, model)
        cal = sim_camera_model(pf)
        ctl = Controller(pf, printer, SimCamera(printer, cal, seed=3), cal, Policy(), report_dir=str(out))
        ctl.defer_frames = defer

        async def go():
            recs = []
            for i in span:
                printer.print_layer(pf.layer(i))
                recs.append(await ctl.handle_layer(LayerContext(i, pf.layer(i).z)))
            return recs
        return ctl, asyncio.run(go())

    _, now = run(tmp_path / "now", False)
    ctl, later = run(tmp_path / "later", True)
    names = [f for r in later for f in r.frames]
    assert names and names == [f for r in now for f in r.frames]
    assert not [n for n in names if (tmp_path / "later" / n).exists()]       # nothing written in the hold
    assert ctl.write_frames() == [] and not ctl.pending_frames
    for r in later:
        for cap in r.captures:
            img = cv2.imread(str(tmp_path / "later" / cap["frame"]))
            assert img is not None and img.size > 0
            if cap["roi"] is not None:
                x0, y0, x1, y1 = cap["roi"]
                assert img.shape[:2] == (y1 - y0, x1 - x0)
