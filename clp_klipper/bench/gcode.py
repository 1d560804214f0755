"""Benchmark of the layer model: index speed against gcode-lib, layer lookup, peak memory.

The input is real G-code: the bundled PrusaSlicer bellows (0.1 mm layers, 95 k lines)
concatenated into one file of >= 1 M lines (a plate printed eleven times over), written
to a temporary directory. Both indexers read the same file in the same run.
"""
from __future__ import annotations

import gzip
import json
import os
import subprocess
import sys
import tempfile
import time
import tracemalloc
from importlib import resources

NAME = "gcode"
TARGET_LINES = 1_000_000


def _make_file(tmp: str, quick: bool) -> tuple[str, int]:
    src = resources.files("clp_klipper") / "data" / "bellow_0.1.gcode.gz"
    with src.open("rb") as fh:
        one = gzip.decompress(fh.read())
    n1 = one.count(b"\n")
    copies = 2 if quick else -(-TARGET_LINES // n1)
    path = os.path.join(tmp, "bellows_x%d.gcode" % copies)
    with open(path, "wb") as out:
        for _ in range(copies):
            out.write(one)
    return path, n1 * copies


def _time_index(path: str, runs: int) -> tuple[float, object]:
    from ..gcode.index import index_file

    best, pf = float("inf"), None
    for _ in range(runs):
        t0 = time.perf_counter()
        pf = index_file(path)
        best = min(best, time.perf_counter() - t0)
    return best, pf


def _time_peer(path: str) -> float | None:
    try:
        import gcode_lib
    except ImportError:
        return None
    t0 = time.perf_counter()
    g = gcode_lib.load(path)
    n = sum(1 for _ in gcode_lib.iter_layers(g.lines))
    dt = time.perf_counter() - t0
    return dt if n else None


_RSS_CHILD = r"""
import sys, json
from clp_klipper.gcode import index  # imports first: not part of the figure

def status(key):
    for ln in open("/proc/self/status"):
        if ln.startswith(key):
            return int(ln.split()[1])

try:
    open("/proc/self/clear_refs", "w").write("5")   # reset the high-water mark (Linux)
except OSError:
    pass
base = status("VmRSS:")
pf = index.index_file(sys.argv[1])
print(json.dumps({"base_kb": base, "peak_kb": status("VmHWM:"), "layers": len(pf.layers)}))
"""


def _rss_delta_mb(path: str) -> float | None:
    try:
        res = subprocess.run([sys.executable, "-c", _RSS_CHILD, path], capture_output=True, text=True, timeout=600)
        d = json.loads(res.stdout.strip().splitlines()[-1])
        return round((d["peak_kb"] - d["base_kb"]) / 1024.0, 1)
    except Exception:
        return None


def run(quick: bool = False) -> dict:
    from ..gcode.index import index_file

    with tempfile.TemporaryDirectory(prefix="clp-bench-gcode-") as tmp:
        path, lines = _make_file(tmp, quick)
        file_mb = os.path.getsize(path) / 1e6
        index_file(path)  # warm the page cache and imports
        dt, pf = _time_index(path, 1 if quick else 2)
        cpu0 = time.process_time()
        index_file(path)
        cpu = time.process_time() - cpu0
        peer = _time_peer(path)
        # one layer's contours after indexing
        ks = [1 + (i * 7919) % len(pf.layers) for i in range(2000)]
        t0 = time.perf_counter()
        for k in ks:
            loops = pf.layer(k).loops
            _ = [lp.points for lp in loops]
        lookup_ms = (time.perf_counter() - t0) / len(ks) * 1e3
        # peak memory of indexing: numpy and Python allocations (tracemalloc); the file itself
        # is memory-mapped, and a subprocess's RSS growth is reported beside it
        del pf
        tracemalloc.start()
        index_file(path)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        rss = _rss_delta_mb(path)
    out = {
        "file_lines": lines,
        "file_mb": round(file_mb, 2),
        "index_s": round(dt, 3),
        "index_lines_per_s": int(lines / dt),
        "index_cpu_lines_per_s": int(lines / cpu) if cpu > 0 else None,
        "peer_gcode_lib_s": round(peer, 3) if peer else None,
        "peer_gcode_lib_lines_per_s": int(lines / peer) if peer else None,
        "index_vs_gcode_lib": round(peer / dt, 2) if peer else None,
        "layer_lookup_ms": round(lookup_ms, 5),
        "index_peak_mb": round(peak / 1e6, 1),
        "index_peak_vs_file": round(peak / 1e6 / file_mb, 2),
        "index_rss_delta_mb": rss,
    }
    return out
