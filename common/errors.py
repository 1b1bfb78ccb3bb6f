"""Why a run stopped when it cannot go on: the one error type for conditions that
need the user (a lost node, a full disk), as opposed to bad configuration
(``ConfigError``) or bad data (``BadInputError``)."""

from __future__ import annotations


class RunStopped(RuntimeError):
    """The run stopped cleanly; the message says why and what to do next (the CLI
    prints it and exits with status 3)."""
