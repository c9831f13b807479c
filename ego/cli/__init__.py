"""The ego's command-line tools, one thin module per `coop` command.

Each module's docstring starts with the command's one-line help; it has `add_arguments(parser)` and
`run(args) -> int`, parses and prints, and calls the library (ego.training, ego.bench, ego.pose,
ego.experiments) for the work.
"""
