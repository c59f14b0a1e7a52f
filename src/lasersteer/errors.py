"""One error hierarchy for the whole package.

Every message says what was wrong and what to do about it, because the CLI
prints ``str(error)`` as its single line of output.
"""

from __future__ import annotations

__all__ = [
    "LaserSteerError",
    "InputError",
    "ImageError",
    "MaskError",
    "PlanFormatError",
    "PlanningError",
    "OrderingError",
    "NotAvailableError",
    "OutputError",
    "ProcedureIncomplete",
]


class LaserSteerError(Exception):
    """Root of every error lasersteer raises on purpose."""


class InputError(LaserSteerError, ValueError):
    """A file or argument given to lasersteer is unusable."""


class ImageError(InputError):
    """An image could not be read or has the wrong shape, dtype or depth."""


class MaskError(InputError):
    """A label mask is empty, all foreground, or does not match its image."""


class PlanFormatError(InputError):
    """A plan file is not valid ``lasersteer.plan/1`` JSON."""


class PlanningError(LaserSteerError):
    """A scan path could not be planned from otherwise valid input."""


class OrderingError(PlanningError):
    """The region-ordering solver was asked for something it cannot do."""


class NotAvailableError(LaserSteerError):
    """A requested capability needs a component that is not installed or not built yet."""


class OutputError(LaserSteerError, OSError):
    """An output file or folder could not be written."""


class ProcedureIncomplete(LaserSteerError):
    """A procedure stopped or ran out of time before its path was done (the CLI exits 3)."""

    exit_code = 3
