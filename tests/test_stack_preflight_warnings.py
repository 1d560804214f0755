"""What the G-code reader forgave, said where a Klipper user looks, on the real stack:
a PrusaSlicer file whose end G-code kept an unexpanded placeholder (`G1 X0 Y{machine_depth}`,
as a Cura profile moved to another slicer leaves) is prepared and printed; at print start
the console names the line and what Klipper will do with it; inspection is not turned off
for it; Klipper then stops at that line, as the warning said (and the real Mainsail
client.cfg's on_error_gcode cancels the print). `camera: sim` is the only
stand-in."""
from __future__ import annotations

import pytest

from stack import Stack, first_layers

pytestmark = pytest.mark.stack

LAYERS = 3


def test_placeholder_warned_at_print_start(tmp_path, bundled_bellow):
    src = first_layers(bundled_bellow(0.3), tmp_path / "bellow_placeholder.gcode", LAYERS)
    text = src.read_text()
    cut = text.index("M104 S0")
    src.write_text(text[:cut] + "G1 X0 Y{machine_depth} F3000\n" + text[cut:])
    with Stack(tmp_path, clp_options={"camera": "sim", "sim_preset": "good", "sim_seed": 1}) as st:
        st.upload(src)
        st.post("/printer/print/start", filename=src.name)
        state = st.wait_print_state("complete", "error", "cancelled", timeout=120)
        said = [m["message"] for m in st.gcode_store(400) if m["type"] == "response"]
        warn = [m for m in said if "{machine_depth}" in m]
        assert warn, said[-20:]
        assert "Klipper" in warn[0] and "line" in warn[0]
        assert not any("preflight failed" in m for m in said)
        assert st.hold()["held"] == LAYERS                        # inspection stayed on
        # Klipper stopped at that line (Mainsail's on_error_gcode then cancels the print)
        assert state in ("error", "cancelled")
        assert any("machine_depth" in m or "Unable to parse" in m for m in said if m.startswith("!!"))
