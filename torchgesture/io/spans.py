"""A time span with a label: the unit of every annotation tier and every detection."""
from __future__ import annotations

import dataclasses

__all__ = ["Span"]


@dataclasses.dataclass(frozen=True)
class Span:
    """A labelled interval ``[start, end)`` in seconds.

    >>> Span(1.0, 2.5, "nod", session="s01").duration
    1.5
    """

    start: float
    end: float
    label: str
    session: str = ""
    score: float | None = None

    @property
    def duration(self) -> float:
        return self.end - self.start

    def overlaps(self, other: "Span") -> bool:
        """True when the two spans share some time (and the same session, when both name one)."""
        if self.session and other.session and self.session != other.session:
            return False
        return self.start < other.end and other.start < self.end
