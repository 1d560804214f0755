"""`clp demo`'s index.html and its words, and its worker processes: a short real demo (the bundled
bellows, the simulated printer and camera, the real controller and detection), run as a user
would, in a subprocess."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

from report_fixture import parse


def _text(page) -> str:
    return " ".join(" ".join(page.text).split())


def _demo(out, layers: int, **kw):
    return subprocess.Popen([sys.executable, "-m", "clp_klipper", "demo", "--report", str(out), "--layers", str(layers)],
                            text=True, **kw)


def test_demo_index_one_measure_each_and_no_leaked_semaphores(tmp_path):
    out = tmp_path / "demo"
    p = _demo(out, 2, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    stdout, stderr = p.communicate(timeout=300)
    assert p.returncode == 0, stderr[-2000:]
    assert "leaked" not in stderr and "resource_tracker" not in stderr and "Traceback" not in stderr, stderr[-2000:]
    index = out / "index.html"
    assert f"open the results: {index}" in stdout          # the path printed at the end
    summ = json.loads((out / "summary.json").read_text())["results"]
    page = parse(index)
    assert not page.errors
    hrefs = {a["href"] for a in page.find("a")}
    assert {f"{n}/report.html" for n in ("good", "medium", "poor")} <= hrefs
    assert all((out / h).is_file() for h in hrefs)
    text = _text(page)
    for name, t in summ.items():
        # Both measures, each under its own name, in the CLI table and the index ...
        assert f'{t["defects_open"]} → {t["defects_closed"]}' in text
        assert f'{t["camera_found"]} → {t["camera_still_seen"]}' in text
        row = next(ln for ln in stdout.splitlines() if ln.strip().startswith(name))
        assert re.search(rf'\b{t["defects_open"]} -> {t["defects_closed"]}\b', row)
        assert re.search(rf'\b{t["camera_found"]} -> {t["camera_still_seen"]}\b', row)
        # ... and on the report page, with the same words.
        rep = _text(parse(out / name / "report.html"))
        assert f'Defects still seen {t["camera_still_seen"]} after correction, of {t["camera_found"]} found at first inspection' in rep
        assert f'Defects left in the part {t["defects_closed"]}' in rep
        assert f'{t["defects_open"]} left with the loop off (simulated truth)' in rep
    # the inspection column says why it is not a prepared print's figure (no wipe tower in the demo)
    assert "inspection/layer: the simulated head moves to the capture pose and back" in " ".join(stdout.split())
    for words in ("defects left in the part", "camera tallies", "found -> still seen"):
        assert words in stdout
    assert "Defects left in the part" in text and "Camera tallies: found → still seen" in text


def _session_pids(sid: int) -> list[int]:
    pids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                if os.getsid(int(d)) == sid:
                    pids.append(int(d))
            except OSError:
                pass
    return pids


def test_demo_stopped_by_sigterm_leaves_no_worker_and_no_warning(tmp_path):
    """A demo killed by SIGTERM (a CI timeout, a closed terminal) stops its workers and
    leaves nothing for multiprocessing's resource tracker to warn about."""
    err = tmp_path / "stderr.txt"
    with open(err, "w") as fh:
        p = _demo(tmp_path / "demo", 3, stdout=subprocess.DEVNULL, stderr=fh, start_new_session=True)
        try:
            deadline = time.monotonic() + 120
            while "layers" not in err.read_text() and time.monotonic() < deadline and p.poll() is None:
                time.sleep(0.2)         # the first progress line: the workers are running
            assert p.poll() is None, "the demo ended before it could be stopped"
            assert len(_session_pids(p.pid)) >= 3        # the demo, the resource tracker, a worker at least
            p.send_signal(signal.SIGTERM)
            p.wait(timeout=30)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
    deadline = time.monotonic() + 15
    while _session_pids(p.pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = _session_pids(p.pid)
    for pid in left:                     # our own leftovers, by id, so that a failure cleans up
        os.kill(pid, signal.SIGKILL)
    assert left == [], "processes left behind"
    text = err.read_text()
    assert p.returncode != 0 and "interrupted" in text
    assert "leaked" not in text and "Traceback" not in text, text[-2000:]


def test_signal_handlers_only_where_the_default_applies():
    """SIGTERM/SIGHUP stop the demo through its clean-up; a SIGHUP ignored (nohup) stays ignored;
    the handlers are put back afterwards."""
    from clp_klipper.hosts.simdemo import _stop_on_term

    old_term, old_hup = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGHUP)
    try:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGHUP, signal.SIG_IGN)
        with _stop_on_term():
            assert callable(signal.getsignal(signal.SIGTERM))
            assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN
            try:
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(1)
                raise AssertionError("SIGTERM did not stop the run")
            except KeyboardInterrupt:
                pass
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
        assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGHUP, old_hup)
