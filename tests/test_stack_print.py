"""The main path on the real stack: a real PrusaSlicer bellows file uploaded
through Moonraker (prepared on upload by the [clp_klipper] component), printed
by real Klippy in file-output mode with `printer.print.start`, every layer held
by CAPTURE_LAYER and answered by the controller with `camera: sim` (the only
stand-in: there is no camera here; it renders the layer being printed with a
seeded defect model).

Klipper-side evidence: the [clp_hold] extra's counters and the extrusion
Klipper's toolhead did during each hold (`printer.clp_hold.extruded`), the
wipe counter of the macros, how often the user's real Mainsail PAUSE / RESUME
ran (their `_CLIENT_VARIABLE` hooks), `print_stats.state` polled through the
print, and Moonraker's console history (gcode_store).
"""
from __future__ import annotations

import json
import threading
import time
import urllib.request

import pytest

from stack import Stack, first_layers

pytestmark = pytest.mark.stack

LAYERS = 8
OPTIONS = {"camera": "sim", "sim_preset": "poor", "sim_seed": 3, "light_on_gcode": "M118 clp-test light on", "light_off_gcode": "M118 clp-test light off",
           "light_settle": 0.05}


@pytest.fixture(scope="module")
def printed(tmp_path_factory, bundled_bellow):
    tmp = tmp_path_factory.mktemp("stack-print")
    src = first_layers(bundled_bellow(0.3), tmp / "bellow_first.gcode", LAYERS)
    # set up by install/install.sh, as on a user's host (docs/install.md)
    with Stack(tmp, clp_options=OPTIONS, installer=True) as st:
        assert (st.data / "config" / "clp.cfg").is_symlink()
        upload = st.upload(src)
        notes = st.listen("notify_clp_layer")
        polls: list[tuple[float, bool, str]] = []
        stop = threading.Event()

        def poll():
            while not stop.is_set():
                t = time.perf_counter()
                s = st.get("/server/clp/status")
                ps = st.query("print_stats")["print_stats"]["state"]
                polls.append((time.perf_counter() - t, s["holding"] is not None, ps))
                time.sleep(0.05)

        th = threading.Thread(target=poll, daemon=True)
        t0 = time.monotonic()
        st.post("/printer/print/start", filename=src.name)
        th.start()
        state = st.wait_print_state("complete", "error", "cancelled", timeout=240)
        stop.set()
        th.join(5)
        notes.close()
        # the component finishes the report right after the state change
        st.wait_until(lambda: st.get("/server/clp/status")["print"] and not st.get("/server/clp/status")["print"]["active"],
                      timeout=20, what="report finished")
        yield {"st": st, "src": src, "upload": upload, "state": state, "polls": polls,
               "wall_s": time.monotonic() - t0, "status": st.get("/server/clp/status"),
               "macro": st.macro_vars("_CLP_STATE"), "hold": st.hold(), "user": st.user_runs(),
               "store": st.gcode_store(), "notes": notes.items}


def test_prepared_on_upload_with_metadata(printed):
    st, src = printed["st"], printed["src"]
    stored = (st.data / "gcodes" / src.name).read_bytes()
    assert stored.count(b"\nCAPTURE_LAYER LAYER=") == LAYERS
    assert stored.count(b"\nWIPE_Z LAYER=") == LAYERS
    # every original line is still there, in order
    orig = src.read_bytes().splitlines()
    kept = [l for l in stored.splitlines()
            if not l.startswith((b"CAPTURE_LAYER", b"WIPE_Z", b"; clp-klipper prepared", b"; clp wipe: "))]
    assert kept == orig
    meta = st.get("/server/files/metadata", filename=src.name)
    assert meta["size"] == len(stored)
    assert meta["slicer"] == "PrusaSlicer"
    assert meta.get("estimated_time", 0) > 0
    prep = printed["status"]["prepared_uploads"][-1]
    assert prep["filename"] == src.name and prep["layers"] == LAYERS and not prep.get("error")


def test_print_completes_every_layer_captured_once(printed):
    assert printed["state"] == "complete"
    h = printed["hold"]
    assert h["holds"] == LAYERS and h["held"] == LAYERS and h["holding"] is False
    assert h["watchdog"] == 0 and h["skipped"] == 0 and h["no_controller"] == 0 and h["declined"] == 0
    assert h["last_outcome"] == "released"
    rep = printed["st"].get("/server/clp/report")["report"]
    assert [l["index"] for l in rep["layers"]] == list(range(1, LAYERS + 1))
    assert all(l.get("error") is None for l in rep["layers"][1:]), rep["layers"]


def test_users_pause_and_resume_never_ran(printed):
    assert printed["user"]["pause"] == 0
    assert printed["user"]["resume"] == 0


def test_never_paused_while_only_clp_held(printed):
    # Mainsail shows print_stats.state: a clp hold is not a pause (no "Paused", no notifier)
    states = [ps for _, _, ps in printed["polls"]]
    held = [ps for _, holding, ps in printed["polls"] if holding]
    assert held, "no poll landed during a hold"
    assert states.count("paused") == 0, states


def test_console_history_has_no_internals(printed):
    # what Mainsail's console shows after a reload: no internal commands of ours
    cmds = [m["message"] for m in printed["store"] if m["type"] == "command"]
    assert not [c for c in cmds if "_CLP" in c or "clp iron" in c or "CLP_HOLD" in c], cmds
    resp = [m["message"] for m in printed["store"] if m["type"] == "response" and "clp" in m["message"].lower()]
    layer_lines = [r for r in resp if r.startswith("clp: layer ")]
    assert len(layer_lines) == LAYERS, resp


def test_ironing_only_on_corrected_layers(printed):
    rep = printed["st"].get("/server/clp/report")["report"]
    extruded = {int(l): e for l, e in printed["hold"]["extruded"]}
    corrected = [l["index"] for l in rep["layers"] if l["corrected"]]
    clean = [l["index"] for l in rep["layers"] if l["judged"] and not l["corrected"]]
    assert corrected and clean, "this seed gives both kinds of layers"
    for n in corrected:
        assert extruded[n] > 0.5, f"layer {n} corrected but Klipper's extruder did not move in the hold"
    for n in clean:
        assert extruded[n] == 0.0, f"clean layer {n}: Klipper extruded {extruded[n]} mm during the hold"


def test_wipe_every_layer(printed):
    assert printed["macro"]["wipes"] == LAYERS


def test_console_line_per_layer_and_notification_fields(printed):
    lines = [m["message"] for m in printed["store"] if m["type"] == "response" and m["message"].startswith("clp: layer ")]
    assert [int(l.split()[2].rstrip(":")) for l in lines] == list(range(1, LAYERS + 1))
    notes = [p[0] for p in printed["notes"]]
    assert [n["layer"] for n in notes] == list(range(1, LAYERS + 1))
    assert all("hold_s" in n and "outcome" in n and "defects_before" in n for n in notes)
    last = printed["status"]["last_layer"]
    assert last["layer"] == LAYERS and last["outcome"] == "released" and last["hold_s"] > 0


def test_report_linked_to_history_and_kept(printed):
    st = printed["st"]
    jobs = st.get("/server/history/list", limit=1)["jobs"]
    assert jobs and jobs[0]["filename"] == printed["src"].name and jobs[0]["status"] == "completed"
    job_id = jobs[0]["job_id"]
    by_job = st.get("/server/clp/report", job_id=job_id)
    assert by_job["job_id"] == job_id and len(by_job["report"]["layers"]) == LAYERS
    d = by_job["report_dir"]
    assert json.load(open(f"{d}/moonraker.json"))["job_id"] == job_id
    code, body = st.http_error("GET", "/server/clp/report", params={"job_id": "FFFFFF"})
    assert code == 404


def test_image_endpoint(printed):
    st = printed["st"]
    rep = st.get("/server/clp/report")["report"]
    n = next(l["index"] for l in rep["layers"] if l["frames"])
    for kind in ("raw", "annotated"):
        code, ctype, data = st.request("GET", "/server/clp/image", params={"layer": n, "kind": kind}, raw=True)
        assert code == 200 and ctype.startswith("image/jpeg") and data[:2] == b"\xff\xd8"
    code, _ = st.http_error("GET", "/server/clp/image", params={"layer": n, "kind": "thermal"})
    assert code == 400
    code, _ = st.http_error("GET", "/server/clp/image", params={"layer": 999, "kind": "raw"})
    assert code == 404


def test_status_answers_during_holds(printed):
    during = [dt for dt, holding, _ in printed["polls"] if holding]
    assert during, "no status request landed during a hold"
    # Responsiveness is measured (tests/stack_bench.py), not asserted; it must answer at all.
    assert max(during) < 5.0


def test_light_on_around_every_capture(printed):
    # light_on_gcode / light_off_gcode ran on Klipper around each capture, and the light ends off
    said = [m["message"] for m in printed["store"] if m["type"] == "response" and "clp-test light" in m["message"]]
    rep = printed["st"].get("/server/clp/report")["report"]
    captures = sum(1 + l["passes"] for l in rep["layers"] if l["judged"] or l.get("error"))
    assert said and len(said) % 2 == 0 and len(said) // 2 >= LAYERS
    assert all("on" in a and "off" in b for a, b in zip(said[::2], said[1::2]))
    assert len(said) // 2 <= captures + LAYERS
    assert rep["settings"]["light"]["on"] == OPTIONS["light_on_gcode"]


def test_job_history_carries_clp_fields(printed):
    """What Mainsail's job-details dialog shows: Moonraker's history entry with clp's
    auxiliary fields, each with a unit and a value (set before the last layer's release)."""
    st = printed["st"]
    job = st.get("/server/history/list", limit=1)["jobs"][0]
    aux = {a["name"]: a for a in job["auxiliary_data"] if a["provider"] == "clp_klipper"}
    assert set(aux) == {"layers_inspected", "layers_corrected", "defects_found", "defects_left",
                        "inspection_time", "correction_time"}
    assert all(a["value"] is not None and a["units"] for a in aux.values()), aux
    rep = st.get("/server/clp/report", job_id=job["job_id"])["report"]
    judged = [l for l in rep["layers"] if l["judged"]]
    assert aux["layers_inspected"]["value"] == len(judged)
    assert aux["layers_corrected"]["value"] == sum(1 for l in judged if l["corrected"])
    assert aux["defects_found"]["value"] == sum(l["defects_before"] for l in judged)
    assert aux["defects_left"]["value"] == sum(
        l["defects_after"] if l["defects_after"] is not None else l["defects_before"] for l in judged)
    assert aux["correction_time"]["value"] >= 0 and aux["inspection_time"]["value"] > 0


def test_hold_asks_klipper_no_status_query(printed):
    """The layer's start (where the hold left the head, what is excluded) comes with the layer
    call, each block's answer says where it left the head: the controller never waits for an
    objects/query (Klippy answers those on its 0.25 s status tick), and the split says where
    the hold's time went."""
    st = printed["st"]
    d = st.data / "clp" / "reports" / printed["status"]["print"]["report"]
    entries = [e for e in json.loads((d / "moonraker.json").read_text())["layers"] if e.get("judged")]
    assert entries
    for e in entries:
        split = e["hold_split_ms"]
        assert "port_state" not in split and "port_excluded_objects" not in split, split
        assert split["start_state"] < 250 and split["capture"] > 0 and split["detect"] > 0
        assert split["layer_call"] <= 1000 * e["hold_s"] + 1
