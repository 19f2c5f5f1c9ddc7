"""Sequence numbers per publisher: count the messages lost on the bus between two that arrived.

The Python Zenoh wheel has no drop counters (its `stats` feature is off), so a message that matters
carries its publisher's own counter (1, 2, ...; `CostRows.seq`), and the receiver counts the gaps.
"""

from __future__ import annotations


class SeqGaps:
    """Gaps in each source's sequence numbers.

    `see(source, seq)` returns how many messages of `source` were lost just before this one. A number at
    or below the last one seen is a restarted publisher (its counter starts again) or a duplicate: no gap,
    counting goes on from it. Zero or negative numbers are not counted (a publisher that does not number).
    """

    def __init__(self) -> None:
        self.last: dict[str, int] = {}
        self.received = 0
        self.lost = 0
        self.lost_by: dict[str, int] = {}

    def see(self, source: str, seq: int) -> int:
        if seq <= 0:
            return 0
        self.received += 1
        prev = self.last.get(source)
        self.last[source] = seq
        if prev is None or seq <= prev:
            return 0
        gap = seq - prev - 1
        if gap:
            self.lost += gap
            self.lost_by[source] = self.lost_by.get(source, 0) + gap
        return gap
