"""CPU time of detection in two checkouts, alternated in one run (timing on a shared machine is noisy).

    python tools/vision_ab.py BASE_DIR NEW_DIR [--rounds 8] [--reps 10] [--threads 1]

One worker process per checkout (PYTHONPATH=that dir) renders the speed benchmark's 4K frame
(`clp bench --only vision`: the bellows layer with most loops, 3 defects, seed 11) and, on
each round, times `reps` calls of each measurement with time.process_time (CPU time of the
whole process: all of OpenCV's threads count). The two workers take turns round by round;
the figures are the best and the median over all calls, the page faults per call, and the
load average before and after. `--only detect` times detect alone, call after call, as the
benchmark's detect_4k_ms loop does (the other measurements in between change what the
allocator keeps, hence the page faults).

Measurements: detect (registration on, as the benchmark's detect_4k_ms), detect without
registration, register() alone, and detect with the layer's lines (coverage, as the
controller calls it).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

NAMES = ("detect", "detect_unregistered", "register", "detect_coverage")


def worker(threads: int, only: str | None = None) -> None:
    import resource
    import time

    import cv2

    from clp_klipper.bench.vision import bellows_file
    from clp_klipper.gcode.moves import layer_moves
    from clp_klipper.vision.camera import CameraModel
    from clp_klipper.vision.detect import detect
    from clp_klipper.vision.pose import capture_pose
    from clp_klipper.vision.register import register
    from clp_klipper.vision.render import render_layer

    pf = bellows_file(0.2)
    cam = CameraModel.example()
    lay = max(pf.layers[1:], key=lambda L: (len(L.loops), sum(len(lp.points) for lp in L.loops)))
    pose = capture_pose(lay.bbox, lay.z, cam)
    mv = layer_moves(pf, lay)
    img, _ = render_layer(cam, pose, lay.z, mv, below=layer_moves(pf, pf.layer(lay.index - 1)),
                          height=lay.height, defects=3, seed=11)
    cv2.setNumThreads(threads)
    fns = {"detect": lambda: detect(img, lay.loops, lay.z, cam, pose),
           "detect_unregistered": lambda: detect(img, lay.loops, lay.z, cam, pose, register=False),
           "register": lambda: register(img, lay.loops, lay.z, cam, pose),
           "detect_coverage": lambda: detect(img, lay.loops, lay.z, cam, pose, coverage=mv)}
    if only:
        fns = {only: fns[only]}
    for f in fns.values():
        f()
    print("ready", flush=True)
    for line in sys.stdin:
        reps = int(line)
        out = {}
        for name, f in fns.items():
            ts = []
            flt = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            for _ in range(reps):
                t = time.process_time()
                f()
                ts.append((time.process_time() - t) * 1e3)
            out[name] = ts
            out[name + ":faults"] = [(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - flt) / reps]
        print(json.dumps(out), flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("base")
    ap.add_argument("new")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1, help="cv2.setNumThreads in the workers (default 1, as the benchmark)")
    ap.add_argument("--only", choices=NAMES, help="time this measurement alone")
    ap.add_argument("--_worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._worker:
        worker(a.threads, a.only)
        return 0
    procs = {}
    for tag, d in (("base", a.base), ("new", a.new)):
        env = dict(os.environ, PYTHONPATH=os.path.abspath(d))
        procs[tag] = subprocess.Popen([sys.executable, os.path.abspath(__file__), a.base, a.new, "--threads", str(a.threads),
                                       *(["--only", a.only] if a.only else []), "--_worker"], env=env, cwd=os.path.abspath(d), stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, text=True)
    for p in procs.values():
        assert p.stdout.readline().strip() == "ready"
    load0 = os.getloadavg()
    ts = {tag: {k: [] for n in NAMES for k in (n, n + ":faults")} for tag in procs}
    for r in range(a.rounds):
        order = ("base", "new") if r % 2 == 0 else ("new", "base")
        for tag in order:
            p = procs[tag]
            p.stdin.write(f"{a.reps}\n")
            p.stdin.flush()
            for n, v in json.loads(p.stdout.readline()).items():
                ts[tag][n] += v
    load1 = os.getloadavg()
    for p in procs.values():
        p.stdin.close()
        p.wait()
    out = {"threads": a.threads, "calls_each": a.rounds * a.reps, "load_before": [round(x, 2) for x in load0],
           "load_after": [round(x, 2) for x in load1]}
    for n in NAMES:
        b, m = ts["base"][n], ts["new"][n]
        if not b:
            continue
        out[n] = {"base_min": round(min(b), 2), "new_min": round(min(m), 2),
                  "base_median": round(statistics.median(b), 2), "new_median": round(statistics.median(m), 2),
                  "saving_min": f"{1 - min(m) / min(b):.1%}", "saving_median": f"{1 - statistics.median(m) / statistics.median(b):.1%}",
                  "base_page_faults_per_call": round(statistics.mean(ts["base"][n + ":faults"])),
                  "new_page_faults_per_call": round(statistics.mean(ts["new"][n + ":faults"]))}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
