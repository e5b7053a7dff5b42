"""Cancellation token shared by a run's caller (CLI, GUI worker) and the core loops.

The core checks :meth:`CancelToken.is_set` between instants and between stages
and stops cleanly, returning what it finished; nothing is raised through a
progress callback.
"""
from __future__ import annotations

import threading

__all__ = ["CancelToken"]


class CancelToken:
    """A thread-safe flag: :meth:`cancel` from any thread, :meth:`is_set` in the loop."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def cancel(self) -> None:
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    def __bool__(self) -> bool:   # `if cancel:` reads as "cancelled"
        return self._event.is_set()
