"""The project's benchmarks, run by `clp bench`.

Each module here defines
    NAME = "gcode"          # group name, `clp bench --only gcode`
    def run(quick: bool) -> dict[str, float | int | str]
returning flat keys (the issue's names, e.g. `index_lines_per_s`). A benchmark
that compares against a peer measures both in the same run and reports the ratio.
"""
