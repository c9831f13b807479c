"""Start the project's programs (`coop-ego`, `coop-agent`, ...) by their installed names.

A tool in shared/ that runs a daemon names the program, never the package that implements it: the
console-script entry point says which module that is, and the program runs under this interpreter.
"""

from __future__ import annotations

import sys
from importlib.metadata import entry_points

from shared.errors import CoopError


def program_argv(name: str) -> list[str]:
    """argv that runs the console script `name` (e.g. "coop-ego") with this interpreter; append its
    arguments. Raises CoopError if no installed distribution provides it."""
    found = list(entry_points(group="console_scripts", name=name))
    if not found:
        raise CoopError(f"program {name!r} is not installed (pip install -e . registers it)")
    module, attr = (part.strip() for part in found[0].value.split(":"))  # console scripts are module:function
    # sys.argv[0] becomes "-c"; the programs set their own prog names
    return [sys.executable, "-c", f"import sys; from {module} import {attr}; sys.exit({attr}())"]
