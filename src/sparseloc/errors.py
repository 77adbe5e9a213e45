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


class FrameError(InputError):
    """One frame's input (its image, or its label for oracle perception) is unusable.

    Attributes:
        frame: index of the frame in the sequence.
        partial: whatever the caller had computed for the frames before it (e.g. a mapping
            name → :class:`~sparseloc.run.LocalizationResult` of frames ``0 … frame − 1``), or
            None when nothing was.
    """

    def __init__(self, source: str | Path | None, problem: str, frame: int, partial=None):
        super().__init__(source, problem)
        self.frame = int(frame)
        self.partial = partial


class LocalizationError(RuntimeError):
    """The back end could not go on (e.g. a singular pose graph); the message names the frame.
    ``partial``: as :class:`FrameError`'s (the results of the frames before it, or None)."""

    def __init__(self, message: str, partial=None):
        super().__init__(message)
        self.partial = partial


class Interrupted(KeyboardInterrupt):
    """A run stopped by Ctrl-C or a termination signal; ``partial`` as :class:`FrameError`'s."""

    def __init__(self, frame: int, partial=None):
        super().__init__(f"interrupted at frame {frame}")
        self.frame = int(frame)
        self.partial = partial
