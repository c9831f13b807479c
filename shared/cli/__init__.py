"""`coop`: the offline tools as subcommands, discovered as plug-ins.

A command is a module registered in the `coop.commands` entry-point group (pyproject.toml, one line per
command: `name = "package.cli.module"`), so this umbrella never names the packages that provide the
commands. A command module has `add_arguments(parser)` and `run(args) -> int`, and the first paragraph of
its docstring is its one-line help. `coop --help` reads those docstrings from the source files without importing
them; only the chosen command's module is imported, so the sides stay independent and start-up stays fast.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import importlib.util
import os
import re
import sys
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, entry_points, version
from pathlib import Path

from shared.errors import CoopError

GROUP = "coop.commands"


@dataclass(frozen=True)
class Command:
    name: str
    module: str  # dotted module path, from the entry point's value

    def help(self) -> str:
        """The first paragraph of the module's docstring, read from its source without importing it."""
        spec = importlib.util.find_spec(self.module)
        if spec is None or spec.origin is None or not spec.origin.endswith(".py"):
            return ""
        doc = ast.get_docstring(ast.parse(Path(spec.origin).read_text(encoding="utf-8")))
        first = " ".join(doc.strip().split("\n\n")[0].split()) if doc else ""  # the first paragraph
        return re.sub(r"^`coop [^`]*`:\s*", "", first).rstrip(".")  # "`coop inspect LOG`: topics..." -> "topics..."


def discover(group: str = GROUP) -> dict[str, Command]:
    """Every registered command by name, sorted; an entry point's value is a module (no `:attr`)."""
    found = {ep.name: Command(ep.name, ep.value.split(":")[0].strip()) for ep in entry_points(group=group)}
    return dict(sorted(found.items()))


LOG_LEVELS = ["DEBUG", "INFO", "WARNING", "ERROR"]  # --log-level of the daemons and tools


def package_version() -> str:
    """The installed coop's version (what `--version` prints)."""
    try:
        return version("coop")
    except PackageNotFoundError:
        return "(not installed)"


def main(argv: list[str] | None = None) -> int:
    commands = discover()
    parser = argparse.ArgumentParser(prog="coop", description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--version", action="version", version=f"coop {package_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    if not commands:  # an install without metadata (e.g. a bare source tree on sys.path)
        parser.error("no commands are registered: install the project (pip install -e .) to register them")
    argv = sys.argv[1:] if argv is None else argv
    wanted = next((a for a in argv if not a.startswith("-")), None)
    modules = {}
    listing = wanted not in commands  # only a listing (`coop --help`, a typo) shows every command's help line
    for name, command in commands.items():
        text = command.help() if listing or name == wanted else None
        p = sub.add_parser(name, help=text, description=text)
        p.add_argument("--version", action="version", version=f"coop {name} {package_version()}")
        if name == wanted:  # only the chosen subcommand pays for its imports
            module = importlib.import_module(command.module)
            module.add_arguments(p)
            modules[name] = module
    args = parser.parse_args(argv)
    try:
        code = int(modules[args.command].run(args) or 0)
        sys.stdout.flush()  # here, not at exit, so a closed pipe is seen below
        return code
    except CoopError as e:  # bad input a user can fix: one line naming it, exit 2, no traceback
        print(f"coop {args.command}: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `coop inspect FILE | head`: the reader left; say nothing more, as Unix tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
