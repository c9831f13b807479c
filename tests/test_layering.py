"""The layers: agent/ and ego/ never reach each other, and shared/ reaches neither.

"Reaching" is an import statement, a module named as a string for `importlib.import_module` or
`__import__`, a `-m module` target in an argument list, or any other string that reads as a module path of
the forbidden package ("ego.daemon", "agent.sim.render:main"). The `coop` umbrella finds the commands of
agent/ and ego/ through entry points (pyproject.toml), and shared/ starts the daemons by program name
(shared/programs.py), so none of these is needed.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {"agent": {"ego"}, "ego": {"agent"}, "shared": {"agent", "ego"}}
MODULE_PATH = re.compile(r"^([a-z_][a-z0-9_]*)(\.[a-z_][a-z0-9_]*)+(:[A-Za-z_]\w*)?$")
IMPORTERS = {"import_module", "__import__", "find_spec"}
FILE_SUFFIXES = {"yaml", "yml", "json", "json5", "mcap", "pt", "py", "md", "txt", "png", "csv", "log", "service"}


def _strings(node: ast.AST) -> list[str]:
    return [n.value for n in ast.walk(node) if isinstance(n, ast.Constant) and isinstance(n.value, str)]


def reached_packages(path: Path, package: str) -> set[tuple[str, int]]:
    """(top-level package, line) of everything a file reaches: imports (relative ones resolved), modules
    named as strings to importlib/__import__, `-m` targets, and module-path strings."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out: set[tuple[str, int]] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {(alias.name.split(".")[0], node.lineno) for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # from . import x / from ..y import z: stays inside this package tree
                out.add((package, node.lineno))
            elif node.module:
                out.add((node.module.split(".")[0], node.lineno))
        elif isinstance(node, ast.Call):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
            if name in IMPORTERS and node.args:
                out |= {(s.split(".")[0], node.lineno) for s in _strings(node.args[0])}
        elif isinstance(node, (ast.List, ast.Tuple)):
            items = node.elts
            for a, b in zip(items, items[1:]):
                if isinstance(a, ast.Constant) and a.value == "-m" and isinstance(b, ast.Constant) \
                        and isinstance(b.value, str):
                    out.add((b.value.split(".")[0], b.lineno))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            m = MODULE_PATH.match(node.value)
            if m and node.value.rsplit(".", 1)[-1] not in FILE_SUFFIXES:  # "ego.yaml" is a file name
                out.add((m.group(1), node.lineno))
    return out


def test_no_module_crosses_the_sides() -> None:
    offenders = []
    checked = 0
    for package, banned in FORBIDDEN.items():
        for path in sorted((ROOT / package).rglob("*.py")):
            checked += 1
            for name, line in sorted(reached_packages(path, package)):
                if name in banned:
                    offenders.append(f"{path.relative_to(ROOT)}:{line} reaches {name}")
    assert checked > 30  # the walk really saw the packages
    assert not offenders, "layering broken:\n" + "\n".join(offenders)


def test_the_checker_sees_every_kind_of_reach(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text(
        "import os\n"
        "import importlib\n"
        "def g():\n"
        "    from ego.fusion import TrackFusion\n"
        "    import agent.simulator as s\n"
        "    importlib.import_module('torch')\n"
        "    __import__('numpy')\n"
        "    cmd = [sys.executable, '-m', 'zenoh']\n"
        "    table = {'x': 'mcap.reader:make_reader'}\n"
        "    text = 'the ego sees 3 pedestrians.'\n"  # prose is not a module path
        "    path = 'ego.yaml'\n"  # nor a file name
    )
    reached = {name for name, _ in reached_packages(f, "shared")}
    assert reached == {"os", "importlib", "ego", "agent", "torch", "numpy", "zenoh", "mcap"}


def test_umbrella_finds_every_command_without_naming_its_package() -> None:
    """Every command registered in pyproject.toml is listed by `coop --help`, with its help line."""
    from shared.cli import discover

    commands = discover()
    assert {"demo", "inspect", "replay", "router", "train", "pose", "track-eval", "simulate"} <= set(commands)
    helps = {name: c.help() for name, c in commands.items()}
    assert all(helps.values()), f"commands without a help line: {[n for n, h in helps.items() if not h]}"
    out = subprocess.run([sys.executable, "-m", "shared.cli", "--help"], capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    for name in commands:
        assert name in out.stdout


def test_help_imports_no_command_module() -> None:
    """`coop --help` reads the help lines from source: no command module (and so no torch) is imported."""
    code = ("import sys, contextlib, io\n"
            "from shared.cli import main, discover\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n        main(['--help'])\n    except SystemExit:\n        pass\n"
            "loaded = [c.module for c in discover().values() if c.module in sys.modules]\n"
            "print(loaded, 'torch' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[] False"
