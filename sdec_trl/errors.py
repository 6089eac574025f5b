"""The library's own exception types (every one a ``ValueError``, so callers that catch bad
input keep working)."""

from __future__ import annotations

__all__ = ["NonFiniteError"]


class NonFiniteError(ValueError):
    """A NaN or infinity where a number is due: a next state, a reward, a loss.

    Attributes:
        function: what produced it: ``"dynamics"`` (the next state ``f(s, a) + eps``),
            ``"reward"``, ``"reset state"``, ``"loss"`` or ``"policy"``.
        phase: ``"training"`` or ``"evaluation"`` where known, else ``None``.
        frame: the run's frame count when it happened, where known.
    """

    def __init__(
        self,
        message: str,
        *,
        function: str,
        phase: str | None = None,
        frame: int | None = None,
    ) -> None:
        super().__init__(message)
        self.function = function
        self.phase = phase
        self.frame = frame
