"""Cooperative cancellation of long computations.

A caller that may give up on a computation (e.g. a service answering 504 after its timeout)
hands it a :class:`Cancellation` and calls :meth:`Cancellation.cancel` when it gives up; the
computation calls :meth:`Cancellation.check` between its long steps and stops there with a
:class:`core.errors.CancelledError`. Python cannot interrupt a thread, so this is how a thread
that nobody waits for any more stops spending CPU.
"""

from __future__ import annotations

from core.errors import CancelledError


class Cancellation:
    """A flag set once by whoever gave up on a computation, polled by it from any thread.

    A plain attribute, not a ``threading.Event``: nobody waits on it, a bool's store and
    load are each atomic, and a warm plan makes one per request (an Event, with its
    Condition and lock, takes 4.8 us to make alone, against 0.27 us).
    """

    __slots__ = ("_cancelled",)

    def __init__(self) -> None:
        self._cancelled = False

    def cancel(self) -> None:
        """Ask the computation to stop at its next :meth:`check` (idempotent)."""
        self._cancelled = True

    @property
    def cancelled(self) -> bool:
        """Whether :meth:`cancel` was called."""
        return self._cancelled

    def check(self) -> None:
        """Raise :class:`CancelledError` if the computation was cancelled; else nothing (a
        few hundred nanoseconds, cheap enough between steps of milliseconds)."""
        if self._cancelled:
            raise CancelledError("the computation was cancelled: whoever asked for it "
                                 "stopped waiting (e.g. the request timed out)")
