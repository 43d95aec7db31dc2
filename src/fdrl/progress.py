"""Progress reporting without printing: library code calls a ``Progress``; the CLI renders it.

Library functions take ``progress: Progress = NULL_PROGRESS`` and call ``progress.start(name, total)``,
``progress.advance(name, n)``, ``progress.info(message)``. The CLI passes a rich-based implementation.
"""

from __future__ import annotations

from typing import Protocol


class Progress(Protocol):
    def start(self, name: str, total: int | None) -> None:
        """Begin (or restart) a task called ``name`` with ``total`` units of work."""

    def advance(self, name: str, n: int = 1) -> None:
        """``n`` more units of ``name`` are done."""

    def info(self, message: str) -> None:
        """A one-line status message for the user (the CLI shows it)."""


class NullProgress:
    """Discards everything: the default for library calls and tests."""

    def start(self, name: str, total: int | None) -> None:
        pass

    def advance(self, name: str, n: int = 1) -> None:
        pass

    def info(self, message: str) -> None:
        pass


class RecordingProgress(NullProgress):
    """Keeps the info messages (useful in tests and for the end-of-run summary)."""

    def __init__(self) -> None:
        self.messages: list[str] = []

    def info(self, message: str) -> None:
        self.messages.append(message)


NULL_PROGRESS = NullProgress()
