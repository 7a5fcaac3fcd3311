"""Errors that every layer may raise and the command line reports in one line."""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration that the service refuses; the message names the key.

    Parameters
    ----------
    key : str
        The configuration key at fault, dotted (``loop.period_ms``); empty for the file
        itself.
    reason : str
        What is wrong, folded into one line.
    """

    def __init__(self, key: str, reason: str) -> None:
        reason = " ".join(reason.splitlines())  # one line, whatever a library's text holds
        super().__init__(f"{key}: {reason}" if key else reason)
        self.key = key
        self.reason = reason
