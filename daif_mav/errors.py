"""The exceptions that cross layers: a user's mistake (exit status 2) kept apart from a flight
that cannot go on (exit 1) and from everything else (a bug: its traceback)."""

from __future__ import annotations


class UsageError(ValueError):
    """A user mistake (an option, a file, a plan): printed as one line naming it, exit status 2.

    Raised where input is validated; ``daif-mav`` maps only this to exit status 2 (a bad value
    is still a ValueError to a caller; any other ValueError is a bug, shown with its traceback)."""


class MissionError(UsageError):
    """A plan the companion cannot fly: one line naming the file and the item."""


class TraceError(UsageError):
    """A link trace that cannot be replayed: one line naming the file (and line)."""


class CompanionError(Exception):
    """The flight cannot go on (no autopilot, arming refused for too long...): one-line reason."""


class PathRefused(CompanionError, UsageError):
    """The path or mission cannot be flown from here (its start too far, a bad downloaded
    mission): a usage error, exit status 2."""
