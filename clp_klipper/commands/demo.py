"""`clp demo`: placeholder until the closed loop lands (issue: the closed loop)."""
NAME = "demo"
HELP = "run the full closed loop on the built-in simulated printer and camera"


def add_arguments(p):
    p.add_argument("--report", metavar="DIR", help="where to write the report folder")


def run(args) -> int:
    print("clp demo: not yet available: the closed loop on the simulated printer has not landed yet.")
    return 0
