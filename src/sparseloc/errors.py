"""Errors about a user's input. The CLI prints them as one line and exits with status 2."""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad input: names the input (usually a file) and what is wrong with it."""

    def __init__(self, source: str | Path | None, problem: str):
        self.source = None if source is None else str(source)
        self.problem = problem
        super().__init__(problem if source is None else f"{source}: {problem}")


class MapError(InputError):
    """A map file that is missing, unreadable, malformed or unusable."""


class LocalizationError(RuntimeError):
    """The back end could not go on (e.g. a singular pose graph); the message names the frame."""
