"""`clp demo`: the whole closed loop on the simulated printer and camera, no hardware.

The three bundled bellows files (the paper's actuator sliced at 0.1 / 0.2 / 0.3 mm)
are printed with the matching defect presets (good / medium / poor), each open loop
and closed loop on the same seed; the table compares them like the paper's result.
"""
from __future__ import annotations

import json
import os
import sys
import textwrap
import time

from ..hosts.simdemo import RUNS, figures, layer_counts, run_all  # noqa: F401 (RUNS: the settings)

NAME = "demo"
HELP = "run the full closed loop on the built-in simulated printer and camera (no hardware needed)"

DEFAULT_DIR = "clp-demo-report"

PAPER = ("(the paper, on real prints: leak rate -75.5 / -82.4 / -97.5 %, 13.8-67.4 % of layers corrected, "
         "+8.3-40.4 % time)")


def add_arguments(p) -> None:
    p.add_argument("--report", metavar="DIR", default=DEFAULT_DIR,
                   help=f"where to write the report folders (default: ./{DEFAULT_DIR})")
    p.add_argument("--seed", type=int, default=1, help="seed of the defect model (default: 1)")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.add_argument("--layers", type=int, default=None, metavar="N",
                   help="only the first N layers of each file (a quicker look)")


class Progress:
    def __init__(self, total: int, stream=sys.stderr) -> None:
        self.total, self.done, self.stream = total, 0, stream
        self.t0 = time.perf_counter()
        self.tty = stream.isatty()
        self._last = -1

    def step(self, n: int = 1) -> None:
        self.done += n
        pct = int(100 * self.done / max(1, self.total))
        if not self.tty and pct // 10 == self._last // 10:
            return
        self._last = pct
        width = 30
        fill = int(width * self.done / max(1, self.total))
        line = f"  [{'#' * fill}{'.' * (width - fill)}] {pct:3d} %  {self.done}/{self.total} layers  {time.perf_counter() - self.t0:5.1f} s"
        self.stream.write(("\r" if self.tty else "") + line + ("" if self.tty else "\n"))
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


# Why the demo's inspection time is not the one a prepared print with a calibration gets.
INSPECTION_NOTE = ("the simulated head moves to the capture pose and back at each inspected layer (the demo "
                   "prints no wipe tower); a file prepared with the camera's calibration puts the wipe's "
                   "start at the capture pose, so the nozzle is already there and that travel is gone "
                   "(`clp bench --only control`: the wipe_at_capture_* figures)")


def print_table(table: dict, out=sys.stdout) -> None:
    from ..report.index import CAMERA_NOTE, LEFT_IN_PART_NOTE
    out.write("\n                   defects left in the part         camera tallies\n"
              "  setting  layers  open -> closed loop (simulated)  found -> still seen  layers corrected  time added  inspection/layer\n")
    for name, t in table.items():
        left = f"{t['defects_open']:4d} -> {t['defects_closed']:<4d} (-{t['defects_reduction_pct']:.1f} %)"
        cam = f"{t.get('camera_found', 0):4d} -> {t.get('camera_still_seen', 0):<4d}"
        out.write(f"  {name:7s}  {t['layers']:6d}  {left:31s}  {cam:19s}  {t['corrected_layers_pct']:13.1f} %  "
                  f"{t['time_added_pct']:8.1f} %  {t['inspection_s_per_layer'] or 0:12.2f} s\n")
    for head, note in (("defects left in the part", LEFT_IN_PART_NOTE), ("camera tallies", CAMERA_NOTE),
                       ("inspection/layer", INSPECTION_NOTE)):
        out.write(textwrap.fill(f"{head}: {note}", width=108, initial_indent="  ", subsequent_indent="    ") + "\n")
    out.write(f"  {PAPER}\n")


def run(args) -> int:
    t0 = time.perf_counter()
    report = os.path.abspath(args.report)
    os.makedirs(report, exist_ok=True)
    print("clp demo: the closed loop on a simulated printer and head camera (no hardware, nothing downloaded)")
    print("  the paper's bellows actuator, sliced at 0.1 / 0.2 / 0.3 mm = the good / medium / poor settings")
    total = sum(layer_counts(args.layers).values())
    progress = Progress(total)
    results = run_all(report, args.seed, args.layers, progress)
    progress.close()
    table = figures(results)
    summary = {"seed": args.seed, "results": table, "wall_s": round(time.perf_counter() - t0, 1)}
    from ..control.report import write_json_atomic
    write_json_atomic(os.path.join(report, "summary.json"), summary)
    index = _write_index(report, table, summary)
    if args.json:
        print(json.dumps({**summary, "index": index}, indent=2))
        return 0
    print_table(table)
    print(f"\n  reports: {report}/{{good,medium,poor}}/report.json"
          + (" and report.html" if os.path.exists(os.path.join(report, "good", "report.html")) else "")
          + f"; figures: {report}/summary.json")
    print(f"  done in {summary['wall_s']} s")
    print(f"  open the results: {index}")
    return 0


def _write_index(report: str, table: dict, summary: dict) -> str:
    """index.html beside the three report folders: the table above, each setting linked."""
    from ..report.common import esc
    from ..report.index import write_index

    intro = ('<p class="sub">The closed loop on a simulated printer and head camera: the paper\'s bellows actuator sliced '
             'at 0.1 / 0.2 / 0.3 mm (the good / medium / poor settings), each printed with the loop off (open) and on '
             f'(closed) on the same seed ({esc(summary["seed"])}).</p>')
    footer = (f'<p class="muted">{esc(PAPER)}. Figures: <a href="summary.json">summary.json</a>; '
              f'done in {esc(summary["wall_s"])} s.</p>')
    return str(write_index(report, table, title="clp demo: open loop against closed loop", intro=intro, footer=footer))
