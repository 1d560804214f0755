"""`clp simulate`: the closed loop on the simulated printer and camera for one file."""
from __future__ import annotations

import json
import sys

from ..errors import ClpError

NAME = "simulate"
HELP = "print a G-code file on the simulated printer and camera, open or closed loop, and give the figures"


def add_arguments(p) -> None:
    p.add_argument("file", metavar="FILE", help="G-code file (.gcode or .gcode.gz)")
    p.add_argument("--preset", default="medium", choices=("good", "medium", "poor"),
                   help="defect model after the paper's settings (default: medium)")
    p.add_argument("--seed", type=int, default=1, help="random seed of the defect model (default: 1)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--open-loop", action="store_true", help="no inspection, no correction (the baseline)")
    mode.add_argument("--shadow", action="store_true", help="inspect and record, never correct")
    p.add_argument("--report", metavar="DIR", help="write the report folder (report.json, frames) here")
    p.add_argument("--profile", help="policy profile (profiles.yaml), e.g. filaflex60a")
    p.add_argument("--profiles", metavar="FILE", help="your own profiles file (default: the bundled profiles.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="policy option, e.g. --set threshold=4 --set max_passes=1 (repeatable)")
    p.add_argument("--layers", metavar="A-B", help="only these layers (1-based, inclusive), e.g. 10-40")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def parse_sets(items: list[str]) -> dict:
    out: dict = {}
    for item in items:
        if "=" not in item:
            raise ClpError(f"--set {item!r}: expected KEY=VALUE, e.g. threshold=4")
        k, v = item.split("=", 1)
        k = k.strip()
        if k.startswith("detect."):
            out.setdefault("detect", {})[k[7:]] = _scalar(v)
        else:
            out[k] = _scalar(v)
    return out


def _scalar(v: str) -> object:
    import yaml
    try:
        return yaml.safe_load(v)
    except yaml.YAMLError:
        return v


def parse_range(text: str | None, n: int) -> list[int] | None:
    if not text:
        return None
    try:
        a, _, b = text.partition("-")
        lo, hi = int(a), int(b or a)
    except ValueError:
        raise ClpError(f"--layers {text!r}: expected A-B, e.g. 10-40") from None
    if not 1 <= lo <= hi <= n:
        raise ClpError(f"--layers {text!r}: the file has layers 1..{n}")
    return list(range(lo, hi + 1))


def run(args) -> int:
    from ..control.policy import Policy
    from ..gcode.index import index_file
    from ..hosts.sim import public, simulate

    pf = index_file(args.file)
    if not pf.layers:
        raise ClpError(f"{args.file}: no layers found (is it a sliced G-code file?)")
    overrides = parse_sets(args.set)
    if args.profiles and not args.profile:
        raise ClpError("--profiles FILE needs --profile NAME (which profile of the file to use)")
    policy = (Policy.from_profile(args.profile, overrides, path=args.profiles) if args.profile
              else Policy.from_dict(overrides))
    mode = "open" if args.open_loop else "shadow" if args.shadow else "closed"
    layers = parse_range(args.layers, len(pf.layers))
    res = public(simulate(pf, preset_name=args.preset, seed=args.seed, mode=mode, policy=policy,
                          report_dir=args.report, layers=layers, source_name=args.file.rsplit("/", 1)[-1]))
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    rows = [("layers", res["layers"]), ("inspected", res["inspected"]),
            ("corrected layers", f"{res['corrected_layers']} ({res['corrected_layers_pct']} %)"),
            ("ironing passes", res["passes"]), ("defects injected", res["defects_injected"]),
            ("defects detected", res["defects_detected"]), ("defects remaining", res["defects_remaining"]),
            ("print time open loop", f"{res['time_open_loop_s'] / 60:.1f} min"),
            ("print time this run", f"{res['time_closed_loop_s'] / 60:.1f} min (+{res['time_overhead_pct']} %)"),
            ("inspection per layer", f"{res['inspection_s_per_layer']} s" if res["inspection_s_per_layer"] is not None else "-")]
    print(f"clp simulate {args.file}: preset {res['preset']}, seed {res['seed']}, {mode} loop")
    for k, v in rows:
        print(f"  {k:24s} {v}")
    if res.get("handed_to_user_at_layer"):
        print(f"  handed to the user at layer {res['handed_to_user_at_layer']} (escalation pause): the print waits for them")
    if args.report:
        print(f"  report: {args.report}/report.json")
    sys.stdout.flush()
    return 0
