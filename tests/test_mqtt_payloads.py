"""The MQTT payloads and topic rules (pure functions of hosts/moonraker/mqtt.py)."""
from __future__ import annotations

import pytest

from clp_klipper.hosts.moonraker.history import job_figures
from clp_klipper.hosts.moonraker.mqtt import layer_payload, print_payload, topic_prefix, verdict

LAYERS = [
    {"layer": 1, "judged": True, "defects_before": 0, "defects_after": 0, "corrected": False, "hold_s": 0.4},
    {"layer": 2, "judged": True, "defects_before": 9, "defects_after": 1, "corrected": True, "passes": 1,
     "hold_s": 3.0, "correct_s": 2.5},
    {"layer": 3, "judged": False, "error": "no frame", "hold_s": 5.0},
    {"layer": 4, "skipped": "disabled", "outcome": "not inspected", "hold_s": 0.0},
]


def test_verdicts():
    assert [verdict(e) for e in LAYERS] == ["clean", "corrected", "not_judged", "not_inspected"]


def test_layer_payload_keeps_only_known_keys():
    p = layer_payload({**LAYERS[1], "frames": ["L002_raw.jpg"], "secret_path": "/home/x"}, "a.gcode", "000001")
    assert p["verdict"] == "corrected" and p["filename"] == "a.gcode" and p["job_id"] == "000001"
    assert "frames" not in p and "secret_path" not in p


def test_print_payload_uses_the_job_history_figures():
    meta = {"filename": "a.gcode", "job_id": "000001", "state": "complete", "started": 1.0, "finished": 2.0,
            "layers": LAYERS, "summary": {"x": 1}}
    p = print_payload(meta)
    for k, v in job_figures(LAYERS).items():
        assert p[k] == v
    assert p["layers"] == 4 and p["layers_inspected"] == 2 and p["layers_corrected"] == 1
    assert p["defects_found"] == 9 and p["defects_left"] == 1 and p["layers_not_judged"] == 2


@pytest.mark.parametrize("tmpl,inst,want", [("{instance}/clp", "voron", "voron/clp"),
                                            ("farm/{instance}/clp/", "mk4", "farm/mk4/clp")])
def test_topic_prefix(tmpl, inst, want):
    assert topic_prefix(tmpl, inst) == want


@pytest.mark.parametrize("tmpl", ["", "/", "farm/+/clp", "a/#"])
def test_topic_prefix_refuses(tmpl):
    with pytest.raises(ValueError):
        topic_prefix(tmpl, "x")
