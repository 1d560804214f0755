"""`clp agent` while Moonraker is not there: said once without -v (a warning on stderr),
not once per retry, and SIGTERM still stops it cleanly. No Moonraker here on purpose:
the port is a free one nobody listens on."""
from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_moonraker_is_said_once(tmp_path):
    url = f"ws://127.0.0.1:{_free_port()}/websocket"
    proc = subprocess.Popen([sys.executable, "-m", "clp_klipper", "agent", "--moonraker", url, "--data", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(4.0)                      # several 1 s retries
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    said = [l for l in (out + err).splitlines() if "not reachable" in l]
    assert len(said) == 1, out + err
    assert url in said[0] and "retrying" in said[0]
    assert proc.returncode == 0, err
