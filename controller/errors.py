"""The one error type of the controller package (a :class:`ddmr_errors.UserError`)."""
from __future__ import annotations

from typing import Any

from ddmr_errors import UserError


class SettingsError(UserError, ValueError):
    """A setting (or parameter) has a bad name or value.

    ``key`` is the setting's name as the user wrote it, ``value`` the offending
    value; the message names both so that a scenario author can fix the TOML.
    """

    def __init__(self, key: str, value: Any, reason: str):
        self.key = key
        self.value = value
        self.reason = reason
        super().__init__(f"setting {key!r} = {value!r}: {reason}", key=key, value=value)
