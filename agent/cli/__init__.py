"""The agent's commands of `coop` (one module per command: `add_arguments(parser)`, `run(args) -> int`, the
module docstring's first line its one-line help): bench-detect, render-footage, simulate, track-eval."""
