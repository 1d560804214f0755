import subprocess
import sys

from clp_klipper.cli import build_parser, main


def test_every_command_has_help():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert {"demo", "bench"} <= set(sub.choices)
    for name, p in sub.choices.items():
        assert p.description, f"`clp {name}` has no help text"


def test_no_command_prints_usage_and_fails():
    assert main([]) == 2


def test_module_entry_point_runs():
    res = subprocess.run([sys.executable, "-m", "clp_klipper", "--version"], capture_output=True, text=True)
    assert res.returncode == 0 and "clp-klipper" in res.stdout
