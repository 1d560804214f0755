"""Why is each held-out defect missed, and what are the false alarms? (a diagnostic, not a benchmark)

    PYTHONPATH=. python tools/vision_why.py [--seeds 4242 9191] [--colour black] [--layers 54] [--all]

Renders the held-out frames exactly as `clp bench --only vision` does (`bench.vision.heldout`:
`Light.real`, pores 0.4-2.5 mm, every colour in turn, the same random stream for a seed), keeps
those of `--colour` (all colours: `--colour all`), detects with the default settings and, for
every true pore that no detection matches, says at which step it was lost:

- `not dark`: no pixel of the detector's dark mask within the pore;
- `size`/`core`: its dark component did not reach the size filter (or held no core pixel);
- `ring_cov`, `ring_contrast`, `edge`, `texture`: rejected by that test of
  `candidates._smooth_surroundings` (the first that fails, as the detector applies them), with
  the measured values of every test against their limits;
- `found elsewhere`: a detection covers it but lies too far from its centre.

With `--all` every candidate on the pores (kept or not) is listed. The measurements are made here
again from the detector's own arrays; the tool checks that its verdicts equal the detector's.
"""
from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from clp_klipper.vision import candidates as C  # noqa: E402


def frames(seed: int, layers: int, want: str, every: str | None = None):
    """The bench's held-out frames (bench.vision.heldout_frames) of colour `want` ("all": every one)."""
    from clp_klipper.bench.vision import bellows_file, heldout_frames

    return heldout_frames(bellows_file(), layers, seed, every, keep=None if want == "all" else (lambda c: c == want))


def measure(looks, seg, lab, origin, cid, d, s) -> dict:
    """The values `_smooth_surroundings` judges one candidate by (every test, no short cut);
    `looks`: (the look it judges, the opened look on a dark layer or None)."""
    import cv2

    from clp_klipper.vision import order

    look, opened = looks
    r1 = max(1, int(round(s.ring_mm[0] * seg.px_per_mm)))
    r2 = max(r1 + 2, int(round(s.ring_mm[1] * seg.px_per_mm)))
    r3 = max(r2 + 2, int(round(s.texture_mm * seg.px_per_mm))) if s.texture_mm > 0 else r2
    H, W = look.shape
    (X0, Y0, X1, Y1), sub, ring = C.Scenery(look, seg, lab, origin).ring(cid, d, r1, r2)
    vals = look[Y0:Y1, X0:X1][ring > 0].astype(float)
    out = {"area_px": d.area_px, "size_mm": round(d.size_mm, 2), "ring_n": len(vals)}
    if len(vals) < 12:
        return out
    med = C.median_u8(look[Y0:Y1, X0:X1], ring)
    inside = C.median_u8(look[Y0:Y1, X0:X1], sub)
    q1, q3 = np.percentile(vals, (25, 75))
    out.update(med=med, inside=inside, std=round(float(vals.std()), 2), iqr_sd=round(float(q3 - q1) / 1.349, 2),
               p90=float(np.percentile(vals, 90)), p10=float(np.percentile(vals, 10)), vmax=float(vals.max()),
               contrast=round(1 - inside / max(med, 1e-6), 3), dark=opened is not None,
               low_vs_depth=round(C.low_side(vals, med) / max(med - inside, 1e-6), 3))
    gm = C.grad_mag(look[Y0:Y1, X0:X1])
    k5 = np.ones((5, 5), np.uint8)
    band = cv2.subtract(cv2.dilate(sub, k5), cv2.erode(sub, k5))
    g = gm[band > 0]
    if len(g) and med > inside:
        out["edge_px"] = round((med - inside) / max(float(np.percentile(g, 75)), 1e-3), 2)
        out["edge_lim"] = max(s.edge_mm * seg.px_per_mm, C.EDGE_MIN_PX)
    (X0, Y0, X1, Y1), sel = C.neighbourhood_of(seg, lab, origin, d, r1, r3, (H, W))
    if int(sel.sum()) >= 50:
        tl = look if opened is None else opened
        gm = C.grad_mag(tl[Y0:Y1, X0:X1])
        lvl = C.median_u8(tl[Y0:Y1, X0:X1], sel.view(np.uint8))
        out["rough"] = round(float(order.median(gm[sel])) * seg.px_per_mm / (lvl + C.NOISE_FLOOR), 3)
        out["tex_level"] = lvl
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[4242])
    ap.add_argument("--colour", default="black")
    ap.add_argument("--layers", type=int, default=54)
    ap.add_argument("--every", help="render every frame in this colour (more frames of one colour from the same seed)")
    ap.add_argument("--quiet", action="store_true", help="only the totals")
    ap.add_argument("--all", action="store_true", help="list every candidate on the pores, kept or not")
    a = ap.parse_args(argv)

    from clp_klipper.bench.vision import Tally, _matched, match_pairs, split_voids
    from clp_klipper.vision.detect import DetectSettings, detect

    s = DetectSettings()
    log: list = []
    orig = C._smooth_surroundings

    def spy(look, seg, lab, origin, ids, defects, s_, opened=None):
        keep = orig(look, seg, lab, origin, ids, defects, s_, opened)
        for cid, d, k in zip(ids, defects, keep):
            log.append(((look, opened), seg, lab, origin, int(cid), d, bool(k)))
        return keep

    C._smooth_surroundings = spy
    import clp_klipper.vision.candidates as mod
    mod._smooth_surroundings = spy
    total = Tally()
    say = (lambda *x: None) if a.quiet else print
    reasons: dict[str, int] = {}
    for seed in a.seeds:
        for n, colour, img, truth, lay, cam, pose, light in frames(seed, a.layers, a.colour, a.every):
            log.clear()
            det = detect(img, lay.loops, lay.z, cam, pose, s, keep_arrays=True)
            total.add(det, truth["defects"], truth["voids"])
            found = match_pairs(det.defects + det.gaps, truth["defects"])[1] if det.judged else set()
            lvl = det.brightness.get("median")
            say(f"seed {seed} frame {n} {colour} layer {lay.index}: level {lvl}, gain {light.gain:.2f} glints "
                  f"{light.glints:.2f}/mm2 streaks {light.streaks:.2f} noise {light.noise:.1f}; {len(truth['defects'])} "
                  f"pores, found {len(found)}, detections {len(det.defects)}+{len(det.gaps)} gaps, {det.quality}")
            if not det.judged:
                reasons["unjudged"] = reasons.get("unjudged", 0) + len(truth["defects"])
                continue
            seg = det.segmentation
            for j, t in enumerate(truth["defects"]):
                r_mm = max(1.0, 0.6 * t["size_mm"])
                near = []
                for (look, sg, lab, origin, cid, d, k) in log:
                    dd = math.hypot(d.x_mm - t["x_mm"], d.y_mm - t["y_mm"])
                    if dd <= r_mm:
                        near.append((dd, look, sg, lab, origin, cid, d, k))
                ok = j in found
                if ok and not a.all:
                    continue
                tag = "found" if ok else "MISSED"
                why = ""
                if not ok:
                    px = cam.project_xy(np.array([[t["x_mm"], t["y_mm"]]]), lay.z, pose)[0]
                    if not near:
                        why = "not dark / size / core"
                        if det.dark is not None and px is not None:
                            u, v = int(round(px[0])) - seg.roi[0], int(round(px[1])) - seg.roi[1]
                            rr = max(2, int(0.3 * t["size_mm"] * seg.px_per_mm))
                            win = det.dark[max(0, v - rr):v + rr + 1, max(0, u - rr):u + rr + 1]
                            why = "size/core (dark px %d)" % int((win > 0).sum()) if (win > 0).any() else "not dark"
                    elif any(k for *_, k in near):
                        why = "kept but not matched (too far, joined, or a gap)"
                    else:
                        why = "rejected"
                    reasons[why.split(" (")[0]] = reasons.get(why.split(" (")[0], 0) + 1
                say(f"  {tag} pore {j} at ({t['x_mm']:.2f}, {t['y_mm']:.2f}) {t['size_mm']:.2f} mm: {why}")
                for dd, look, sg, lab, origin, cid, d, k in sorted(near, key=lambda z: z[0])[:4]:
                    m = measure(look, sg, lab, origin, cid, d, s)
                    test = "kept" if k else _first_fail(m, s)
                    if not k and not ok:
                        reasons["  " + test] = reasons.get("  " + test, 0) + 1
                    say(f"    cand {d.size_mm:.2f} mm at {dd:.2f} mm: {'kept' if k else 'rejected: ' + test}  {m}")
            fa = [d for i, d in enumerate(det.defects + det.gaps) if i not in _matched(det.defects + det.gaps, truth["defects"])
                  and not split_voids([d], truth["voids"])[1]]
            for d in fa:
                say(f"  FALSE ALARM at ({d.x_mm:.2f}, {d.y_mm:.2f}) {getattr(d, 'size_mm', 0):.2f} mm")
    print(f"recall {total.recall:.3f} precision {total.precision:.3f} ({total.tp} found, {total.fn} missed, {total.fp} FA)")
    print("reasons:", reasons)
    return 0


def _first_fail(m: dict, s) -> str:
    if "med" not in m:
        return "? (no ring)"
    fails = []
    if m["dark"]:
        if m["low_vs_depth"] > s.ring_cov_dark:
            fails.append(f"ring_cov_dark({m['low_vs_depth']:.3f})")
    elif m["med"] <= 0 or (m["std"] > s.ring_cov * m["med"] and not (0 < s.ring_low and m["low_vs_depth"] <= s.ring_low)):
        fails.append(f"ring_cov(std {m['std'] / max(m['med'], 1e-6):.3f})")
    if m["inside"] > (1 - s.ring_contrast) * m["med"]:
        fails.append(f"ring_contrast({m['contrast']:.3f})")
    if "edge_px" in m and m["edge_px"] > m["edge_lim"]:
        fails.append(f"edge({m['edge_px']:.1f}>{m['edge_lim']:.1f})")
    if "rough" in m and m["rough"] > s.texture_rough:
        fails.append(f"texture({m['rough']:.2f})")
    return ", ".join(fails) or "? (passes here)"


if __name__ == "__main__":
    raise SystemExit(main())
