"""The paper's experiments (issue 5) on recordings written by `coop simulate`: `coop experiments`."""
