"""agent/ and ego/ never import each other; shared/ imports neither (DESIGN.md, "Processes and packages")."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {"agent": {"ego"}, "ego": {"agent"}, "shared": {"agent", "ego"}}


def imported_packages(path: Path, package: str) -> set[tuple[str, int]]:
    """(top-level package, line) of every import statement in a file, relative imports resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {(alias.name.split(".")[0], node.lineno) for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # from . import x / from ..y import z: stays inside this package tree
                out.add((package, node.lineno))
            elif node.module:
                out.add((node.module.split(".")[0], node.lineno))
    return out


def test_no_module_crosses_the_sides() -> None:
    offenders = []
    checked = 0
    for package, banned in FORBIDDEN.items():
        for path in sorted((ROOT / package).rglob("*.py")):
            checked += 1
            for name, line in sorted(imported_packages(path, package)):
                if name in banned:
                    offenders.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    assert checked > 30  # the walk really saw the packages
    assert not offenders, "layering broken:\n" + "\n".join(offenders)


def test_the_checker_sees_imports_anywhere(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text("import os\n\ndef g():\n    from ego.fusion import TrackFusion\n    import agent.simulator as s\n")
    assert {name for name, _ in imported_packages(f, "shared")} == {"os", "ego", "agent"}
