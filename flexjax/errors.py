"""Errors raised at parsing and tracing time (never inside jitted code)."""

from __future__ import annotations


class ConfigError(ValueError):
    """Bad user input: names the offending field and what is allowed.

    ``str(err)`` is a single line ``"<field>: <message>"`` so that the CLI can print it as is and
    exit with status 2.
    """

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")
