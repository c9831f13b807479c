"""Benchmarks of the ego: the measuring side of `coop bench-ego`, `bench-load`, `bench-forecast`, `bench-pose`.

They sit above the runtime (they start coop-ego processes, simulate agents, time the forecaster and the pose
estimators) and return figures; the commands in ego/cli/ print them.
"""
