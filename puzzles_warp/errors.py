"""Exceptions raised at the library's public boundary."""

from __future__ import annotations

import numbers


class InputError(ValueError):
    """A caller's input is invalid: wrong shape, dtype or value.

    Attributes:
        field: dotted name of the offending input (``"frames[2].K"``, ``"params.num_views"``), so
            that the service can answer ``422`` with the field a client must fix.
    """

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.message = message
        self.field = field

    def prefixed(self, prefix: str) -> "InputError":
        """The same error with ``prefix`` put in front of its field (``frames[1]`` + ``.K``)."""
        field = prefix if not self.field else f"{prefix}.{self.field}"
        return InputError(self.message, field)


def real_number(value: object, field: str) -> float:
    """``value`` as a float if it is a real number (Python or NumPy; never a bool or a string),
    else :class:`InputError` naming ``field``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InputError(f"{field} must be a number, got {type(value).__name__}", field)
    return float(value)
