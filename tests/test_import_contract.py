"""The package's layering, checked on the source: gcode <- vision <- control <- hosts/cameras
<- commands. A room imports only the rooms below it (typing-only imports under
`if TYPE_CHECKING:` do not count), so the pure core never reaches a host and no command
is needed to benchmark or to run a host."""
from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "clp_klipper"

BELOW = {
    "errors": set(),
    "gcode": {"errors"},
    "ports": {"gcode", "errors"},
    "vision": {"gcode", "ports", "errors"},
    "report": {"gcode", "vision", "ports", "errors"},
    "control": {"gcode", "vision", "ports", "report", "errors"},
    "cameras": {"gcode", "vision", "ports", "errors"},
    "hosts": {"gcode", "vision", "ports", "report", "control", "cameras", "errors"},
    "bench": {"gcode", "vision", "ports", "report", "control", "cameras", "hosts", "errors"},
    "commands": {"gcode", "vision", "ports", "report", "control", "cameras", "hosts", "bench", "errors"},
}


def _room(rel: Path) -> str:
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _runtime_imports(tree: ast.AST):
    """Import nodes, leaving out those under `if TYPE_CHECKING:`."""
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in node.body:
                for n in ast.walk(sub):
                    skip.add(id(n))
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in skip:
            yield node


def _targets(rel: Path, node) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name.split(".")[1] for a in node.names if a.name.startswith("clp_klipper.")]
    if node.level == 0:
        return [node.module.split(".")[1]] if node.module and node.module.startswith("clp_klipper.") else []
    base = list(rel.parts[:-1])
    base = base[:len(base) - (node.level - 1)] if node.level > 1 else base
    mod = base + (node.module.split(".") if node.module else [])
    if not mod:                      # `from .. import x` at the top: x is the room
        return [a.name for a in node.names]
    return [mod[0]]


def test_rooms_import_only_what_is_below_them():
    bad = []
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG)
        room = _room(rel)
        if room not in BELOW:
            continue                 # cli.py, __main__.py, __init__.py: the entry points
        for node in _runtime_imports(ast.parse(path.read_text())):
            for t in _targets(rel, node):
                if t != room and t in BELOW and t not in BELOW[room]:
                    bad.append(f"{rel}:{node.lineno} imports {t}")
    assert not bad, "\n".join(bad)


def test_the_contract_catches_an_upward_import(tmp_path):
    # the check itself can fail: a vision module importing control is caught
    rel = Path("vision/x.py")
    node = ast.parse("from ..control.policy import Policy").body[0]
    assert _targets(rel, node) == ["control"] and "control" not in BELOW["vision"]
