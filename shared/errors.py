"""The one exception family a user can cause: bad config, bad file, bad message."""

from __future__ import annotations


class CoopError(Exception):
    """An error caused by input (config, file, message); its text names where and what was expected."""


class ConfigError(CoopError):
    """A configuration file or value is wrong: the message names the file, the field and the expectation."""


class MessageError(CoopError):
    """A message on the bus failed validation; `reason` is a short stable counter key."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
