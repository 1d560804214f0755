"""`clp bench`: run the project's benchmarks and print the figures."""
from __future__ import annotations

import importlib
import json
import pkgutil
import sys
import time
from types import ModuleType
from typing import Iterator

from .. import bench

NAME = "bench"
HELP = "run the project's benchmarks (figures as a table, or --json)"


def add_arguments(p) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--only", action="append", metavar="GROUP", help="run only this group (repeatable)")
    p.add_argument("--quick", action="store_true", help="smaller inputs, for a smoke run")


def _groups() -> Iterator[ModuleType]:
    for info in sorted(pkgutil.iter_modules(bench.__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            yield importlib.import_module(f"{bench.__name__}.{info.name}")


def run(args) -> int:
    results: dict[str, object] = {}
    failed = 0
    for mod in _groups():
        name = getattr(mod, "NAME", mod.__name__.rsplit(".", 1)[-1])
        if args.only and name not in args.only:
            continue
        t0 = time.perf_counter()
        try:
            figures = mod.run(quick=args.quick)
        except Exception as exc:  # a broken benchmark must not hide the others
            failed += 1
            figures = {"error": f"{type(exc).__name__}: {exc}"}
        figures[f"{name}_bench_s"] = round(time.perf_counter() - t0, 2)
        results[name] = figures
        if not args.json:
            print(f"== {name}")
            for k, v in figures.items():
                print(f"  {k:40s} {v}")
            sys.stdout.flush()
    if args.json:
        print(json.dumps(results, indent=2))
    return 1 if failed else 0
