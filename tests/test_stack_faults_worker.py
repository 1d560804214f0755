"""The image worker crashing or hanging mid-layer, on the real stack (real Klippy +
real Moonraker + the [clp_klipper] component, `camera: sim`).

Fault injection (the one thing added to the real stack): a small Moonraker
component written by this test, `[clp_test_faults]`, loaded in Moonraker's process
next to [clp_klipper]. It wraps the controller's detection step and, on the layers
the test names, makes detection raise, makes it hang (past a 2 s detect time limit
it sets), blocks the worker thread's event loop, or stops that loop (the worker
crashed). Each such layer is "not judged", its hold released by the component
(not the watchdog), later layers are inspected as usual, and the print completes.
"""
from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from stack import Stack, first_layers, moonraker_python, need_stack

pytestmark = pytest.mark.stack

LAYERS = 6
PLAN = {2: "detect_crash", 3: "detect_hang", 4: "worker_block", 5: "worker_die"}
WATCHDOG = 20

FAULTS_COMPONENT = '''
"""[clp_test_faults]: fault injection for clp-klipper's stack tests (not part of the product)."""
import asyncio, logging, time

def load_component(config):
    return Faults(config)

class Faults:
    def __init__(self, config):
        self.server = config.get_server()
        self.plan = {int(k): v for k, v in (p.split("=") for p in config.get("plan").split(","))}
        self.done = set()

    async def component_init(self):
        # every component is loaded now
        import clp_klipper.control.steps as steps
        comp = self.server.lookup_component("clp_klipper")
        comp.opts.policy_extra["detect_timeout_s"] = 2.0
        orig = steps.run_detect
        faults = self

        def run_detect(*a, **kw):
            layer = comp.active.layer if comp.active is not None else None
            mode = faults.plan.get(layer)
            if mode and layer not in faults.done:
                faults.done.add(layer)
                logging.info("clp_test_faults: %s at layer %s", mode, layer)
                if mode == "detect_crash":
                    raise RuntimeError("injected detection crash")
                if mode == "detect_hang":
                    time.sleep(4.0)
                elif mode == "worker_block":
                    comp.worker.loop.call_soon_threadsafe(time.sleep, 12.0)
                    time.sleep(0.2)
                elif mode == "worker_die":
                    comp.worker.loop.call_soon_threadsafe(comp.worker.loop.stop)
                    time.sleep(0.2)
            return orig(*a, **kw)

        steps.run_detect = run_detect
'''


class FaultStack(Stack):
    def _write_configs(self) -> None:
        super()._write_configs()
        conf = self.data / "config" / "moonraker.conf"
        plan = ",".join(f"{k}={v}" for k, v in PLAN.items())
        conf.write_text(conf.read_text() + f"\n[clp_test_faults]\nplan: {plan}\n")


@pytest.fixture(scope="module")
def faults_component():
    root = need_stack()
    out = subprocess.run([str(moonraker_python(root)), "-c", "import moonraker.components as c; print(c.__path__[0])"],
                         capture_output=True, text=True, check=True)
    path = Path(out.stdout.strip().splitlines()[-1]) / "clp_test_faults.py"
    path.write_text(FAULTS_COMPONENT)
    yield path


def test_worker_faults_are_not_judged_and_released(tmp_path, bundled_bellow, faults_component):
    src = first_layers(bundled_bellow(0.3), tmp_path / "bellow_worker.gcode", LAYERS)
    opts = {"camera": "sim", "sim_preset": "good", "sim_seed": 1}
    with FaultStack(tmp_path, clp_options=opts, extra_printer_cfg=f"[clp_hold]\nwatchdog_timeout: {WATCHDOG}\n") as st:
        st.upload(src)
        st.post("/printer/print/start", filename=src.name)
        assert st.wait_print_state("complete", timeout=150) == "complete"
        st.wait_until(lambda: (st.get("/server/clp/status")["print"] or {}).get("active") is False, timeout=30,
                      what="the report")
        h = st.hold()
        assert h["held"] == LAYERS and h["last_outcome"] == "released"
        assert h["watchdog"] == 0, "the component, not the watchdog, ended every hold"
        rep = st.get("/server/clp/report")["report"]
        layers = {l["index"]: l for l in rep["layers"]}
        log = (st.data / "logs" / "moonraker.log").read_text(errors="replace")
        assert all(f"clp_test_faults: {m} at layer {n}" in log for n, m in PLAN.items()), "a fault was not injected"
        assert "injected detection crash" in (layers[2]["error"] or "")
        assert "detect: timed out after 2 s" in (layers[3]["error"] or "")
        for n in (1, 6):
            assert layers[n]["judged"] and not layers[n]["error"], layers[n]
        status = st.get("/server/clp/status")
        import json
        meta = json.load(open(st.data / "clp" / "reports" / status["print"]["report"] / "moonraker.json"))
        entries = {e["layer"]: e for e in meta["layers"]}
        print("\nhold per layer (s): " + ", ".join(f"{n}:{PLAN.get(n, 'ok')}={entries[n]['hold_s']:.2f}" for n in sorted(entries)))
        for n in (4, 5):
            assert "image worker" in entries[n].get("error", ""), entries[n]
            assert entries[n]["outcome"] == "released" and entries[n]["hold_s"] < WATCHDOG
        for n in (4, 5):
            assert any("image worker" in (l.get("error") or "") for l in rep["layers"] if l["index"] == n)
        for n in (2, 3):
            assert not entries[n]["judged"] and entries[n]["outcome"] == "released"
        lines = [m["message"] for m in st.gcode_store() if m["message"].startswith("clp: layer ")]
        assert sum("not judged" in l for l in lines) >= 4
        # one record per layer: an abandoned layer's late end (its worker gone) is not recorded again
        assert sorted(l["index"] for l in rep["layers"]) == list(range(1, LAYERS + 1))
