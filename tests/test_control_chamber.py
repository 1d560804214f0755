"""The chamber (overview) camera beside the head camera: one frame per inspected layer in
the report, never judged, and a chamber camera that fails never costs the layer. The head
camera is the simulator's rendered camera (no physical camera here); the chamber camera is a
real files source over JPEGs on disk, and one that always fails."""
from __future__ import annotations

import asyncio
import json

import cv2
import numpy as np

from clp_klipper.cameras import open_camera
from clp_klipper.control.controller import Controller
from clp_klipper.control.policy import Policy
from clp_klipper.control.ports import LayerContext
from clp_klipper.errors import CameraError
from clp_klipper.gcode.index import index_file
from clp_klipper.hosts.sim import DefectModel, SimCamera, SimPrinter, preset, sim_camera_model

LAYERS = 4


class Broken:
    async def capture(self, after, timeout=None):
        raise CameraError("chamber camera unplugged")


def run(pf, chamber, tmp):
    printer = SimPrinter(pf, DefectModel(pf, preset("medium"), seed=2))
    cal = sim_camera_model(pf, layers=pf.layers[:LAYERS])
    ctl = Controller(pf, printer, SimCamera(printer, cal, seed=2), cal, Policy(settle_s=0.0), report_dir=str(tmp),
                     chamber_camera=chamber)

    async def go():
        recs = []
        for lay in pf.layers[:LAYERS]:
            printer.print_layer(lay)
            recs.append(await ctl.handle_layer(LayerContext(lay.index, lay.z, lay.bbox)))
        await ctl.finish()
        return recs

    return asyncio.run(go())


def test_chamber_frame_per_layer_in_the_report(bundled_bellow, tmp_path):
    pf = index_file(str(bundled_bellow(0.3)))
    frames = tmp_path / "chamber"
    frames.mkdir()
    for i in range(LAYERS):
        cv2.imwrite(str(frames / f"c{i}.jpg"), np.full((120, 160, 3), 40 + 40 * i, np.uint8))
    recs = run(pf, open_camera(f"files:{frames}/c*.jpg"), tmp_path / "rep")
    assert all(r.judged for r in recs)
    assert [r.chamber_frame for r in recs] == [f"L{i:03d}_chamber.jpg" for i in range(1, LAYERS + 1)]
    rep = json.load(open(tmp_path / "rep" / "report.json"))
    assert [l["chamber_frame"] for l in rep["layers"]] == [r.chamber_frame for r in recs]
    img = cv2.imread(str(tmp_path / "rep" / "L002_chamber.jpg"))
    assert img.shape == (120, 160, 3) and abs(float(img.mean()) - 80) < 3
    assert all("chamber" not in f for r in recs for f in r.frames)  # never judged, not a shot


def test_a_failing_chamber_camera_never_costs_the_layer(bundled_bellow, tmp_path):
    pf = index_file(str(bundled_bellow(0.3)))
    with_broken = run(pf, Broken(), tmp_path / "a")
    without = run(pf, None, tmp_path / "b")
    assert [r.chamber_frame for r in with_broken] == [None] * LAYERS
    assert [(r.judged, r.defects_before, r.corrected, r.error) for r in with_broken] == \
           [(r.judged, r.defects_before, r.corrected, r.error) for r in without]
