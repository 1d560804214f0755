"""report.json in the image worker: written after each layer's answer (off the hold), one
write at a time and in order, complete and atomic at the end. The session and the report
writer are the real ones; the controller is reduced to its writer (no camera here)."""
from __future__ import annotations

import asyncio
import json
import math
import time

from clp_klipper.control.report import ReportWriter
from clp_klipper.hosts.moonraker.options import Options
from clp_klipper.hosts.moonraker.session import PrintSession


class _Ctl:
    def __init__(self, report_dir: str):
        self.writer = ReportWriter(report_dir, "part.gcode", {})
        self.writer.flush_s = math.inf          # as the worker opens it: the session writes
        self.last_view = None


def _session(tmp_path) -> PrintSession:
    sess = PrintSession(Options(), "part.gcode", str(tmp_path / "part.gcode"), str(tmp_path), "http://localhost")
    sess.controller = _Ctl(sess.report_dir)
    return sess


def _layers(sess) -> list[int]:
    with open(sess.controller.writer.path) as fh:
        return [int(l["index"]) for l in json.load(fh)["layers"]]


def test_record_added_in_the_hold_written_after_the_answer(tmp_path):
    async def go():
        sess = _session(tmp_path)
        w = sess.controller.writer
        w.add_layer({"index": 1})            # what the controller does inside the hold
        assert not w.due() and _layers(sess) == []   # nothing written in the hold
        sess.after_layer(None)               # the worker, once the answer is on its way
        await sess.settled()
        assert _layers(sess) == [1]

    asyncio.run(go())


def test_writes_in_order_the_last_has_every_layer(tmp_path, monkeypatch):
    import clp_klipper.control.report as report

    real = report.write_json_atomic
    order: list[int] = []

    def slow_first(path, obj):
        n = len(obj["layers"])
        if n == 1:
            time.sleep(0.2)                  # the first write slow (a busy disk): it must not win
        real(path, obj)
        order.append(n)

    monkeypatch.setattr(report, "write_json_atomic", slow_first)

    async def go():
        sess = _session(tmp_path)
        w = sess.controller.writer
        w.add_layer({"index": 1})
        sess.after_layer(None)
        await asyncio.sleep(0.01)
        for n in (2, 3):
            w.add_layer({"index": n})
        await asyncio.gather(sess.write_report(), sess.write_report())
        await sess.settled()
        assert _layers(sess) == [1, 2, 3]
        order.remove(0)                      # the writer's own first write (an empty report)
        assert order[0] == 1 and order[-1] == 3 and sorted(order) == order

    asyncio.run(go())


def test_skipped_layer_waits_for_the_last_write(tmp_path):
    async def go():
        sess = _session(tmp_path)
        sess.controller.record = []
        sess.controller.writer.add_layer({"index": 1})
        sess.after_layer(None)
        await sess.record_skipped(2, 0.6, "disabled")
        assert _layers(sess) == [1, 2]

    asyncio.run(go())


def test_a_new_worker_restores_answered_layers_the_old_one_did_not_write(tmp_path):
    """A worker writes a layer's record after its answer: killed in between, report.json lacks
    it. The next worker puts it back from the component's entries (figures, no details)."""
    from clp_klipper.hosts.moonraker import rejoin

    sess = _session(tmp_path)
    sess.controller.record = []
    w = sess.controller.writer
    w.add_layer({"index": 1, "judged": True})
    answered = [{"layer": 1, "z": 0.3, "judged": True}, {"layer": 2, "z": 0.6, "judged": True, "defects_before": 4,
                                                        "defects_after": 1, "passes": 1, "corrected": True,
                                                        "frames": ["L002_raw.jpg"]}]
    assert rejoin.restore_answered(sess, answered) == [2]
    assert _layers(sess) == [1, 2]                      # on disk at once
    two = json.load(open(w.path))["layers"][1]
    assert two["corrected"] and two["defects_after"] == 1 and two["passes"] == 1 and two["restored"]
    assert [r.index for r in sess.controller.record] == [2]
    assert rejoin.restore_answered(sess, answered) == []    # once
