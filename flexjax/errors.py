"""Errors raised at parsing and tracing time (never inside jitted code)."""

from __future__ import annotations

import math
from collections.abc import Callable


class ConfigError(ValueError):
    """Bad user input: names the offending field and what is allowed.

    ``str(err)`` is a single line ``"<field>: <message>"`` so that the CLI can print it as is and
    exit with status 2.
    """

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


def check_number(name: str, value, ok: Callable[[float], bool], what: str) -> float:
    """``value`` as a float, or a ValueError ``"<name>: must be a finite number <what>, got
    <value>"`` where it is not a finite number for which ``ok`` holds (library arguments; the
    config's fields raise `ConfigError` instead)."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be a number {what}, got {value!r}") from None
    if not (math.isfinite(x) and ok(x)):
        raise ValueError(f"{name}: must be a finite number {what}, got {value!r}")
    return x
