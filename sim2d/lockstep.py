"""The world's lockstep barrier and holds: pure (no Zenoh, no Pymunk), driven by sim2d/server.py.

Lockstep: the world publishes poses message `seq` = k and starts the next tick only when every
participant has answered k (a VelocityCmd with step >= k), or when `timeout` wall seconds have passed
since the barrier opened (or since the world stopped being held, whichever is later). A participant is a
robot that has sent one command with a step (so an agent that spawns later, or warms up for seconds before
its first command, is waited for from its first command on). A participant that lets the timeout run out
is counted (`missed`), stepped with a zero command by the server and marked stale: it is not waited for
until it answers any step at or after the one it missed, so a frozen agent costs the timeout once, not on
every step. `drop` (its liveliness token went, it was failed or removed) stops waiting for a robot for
good; only `admit` (spawned again, or its token came back) lets its commands make it a participant again.

Holds: while any holder's hold is in force (world time >= its `until`, lease not run out) the world starts
no tick. While held, the barrier's timeout does not run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class Member:
    answered: int = -1  # the highest step answered
    stale: bool = False
    stale_seq: int = -1  # the step it missed when it went stale
    missed: int = 0


class Barrier:
    def __init__(self, timeout: float) -> None:
        if not timeout > 0:
            raise ValueError("the lockstep timeout must be > 0")
        self.timeout = float(timeout)
        self.seq = -1
        self.deadline = math.inf
        self.members: dict[str, Member] = {}
        self.missed: dict[str, int] = {}  # survives drop: what status reports
        self.dropped: dict[str, str] = {}
        self._blocked: set[str] = set()
        self.timed_out_s = 0.0  # wall seconds spent waiting for robots that then did not answer

    # --- input ---------------------------------------------------------------------------------
    def answer(self, rid: str, step: int) -> bool:
        """A command from `rid` answering `step`; True if it counts (makes or keeps rid a participant)."""
        if step < 0 or rid in self._blocked:
            return False
        m = self.members.get(rid)
        if m is None:
            m = self.members[rid] = Member()
            self.dropped.pop(rid, None)
        m.answered = max(m.answered, step)
        if m.stale and step >= m.stale_seq:
            m.stale = False  # alive again: waited for from now on
        return True

    def drop(self, rid: str, reason: str) -> None:
        """No longer wait for rid (token gone, failed, removed); its later commands do not count."""
        self._blocked.add(rid)
        if self.members.pop(rid, None) is not None or rid not in self.dropped:
            self.dropped[rid] = reason

    def admit(self, rid: str) -> None:
        """rid may become a participant again with its next command (spawned again, token back)."""
        self._blocked.discard(rid)

    # --- the step --------------------------------------------------------------------------------
    def open(self, seq: int, now: float) -> None:
        """Poses message `seq` was published at wall time `now`."""
        self.seq = seq
        self.deadline = now + self.timeout

    def hold(self, now: float) -> None:
        """The world is held: the timeout starts again when the hold ends."""
        self.deadline = max(self.deadline, now + self.timeout)

    def waiting(self) -> list[str]:
        return sorted(rid for rid, m in self.members.items() if not m.stale and m.answered < self.seq)

    def ready(self, now: float) -> bool:
        return not self.waiting() or now >= self.deadline

    def wait_left(self, now: float) -> float:
        """Wall seconds until the barrier opens by itself (0 if it is ready)."""
        return 0.0 if self.ready(now) else max(0.0, self.deadline - now)

    def close(self, now: float) -> list[str]:
        """Start the next tick: the participants that did not answer go stale (returned, sorted)."""
        late = self.waiting()
        for rid in late:
            m = self.members[rid]
            m.stale, m.stale_seq = True, self.seq
            m.missed += 1
            self.missed[rid] = self.missed.get(rid, 0) + 1
        if late:
            self.timed_out_s += self.timeout
        return late

    # --- what status reports -----------------------------------------------------------------------
    def waited(self) -> list[str]:
        return sorted(rid for rid, m in self.members.items() if not m.stale)

    def stale(self) -> list[str]:
        return sorted(rid for rid, m in self.members.items() if m.stale)


class Holds:
    def __init__(self) -> None:
        self._h: dict[str, tuple[float, float]] = {}  # holder -> (until world t, expires wall)

    def set(self, holder: str, until: float, lease: float, now: float) -> None:
        if math.isinf(until) and until > 0 or math.isnan(until):
            self._h.pop(holder, None)
        else:
            self._h[holder] = (until, now + max(0.0, lease))

    def release(self, holder: str) -> None:
        self._h.pop(holder, None)

    def held_by(self, t: float, now: float) -> list[str]:
        """Holders in force at world time t and wall time now (lapsed leases are dropped)."""
        for h in [h for h, (_, exp) in self._h.items() if now >= exp]:
            del self._h[h]
        return sorted(h for h, (until, _) in self._h.items() if t >= until)

    def next_change(self, now: float) -> float:
        """Wall seconds until the next lease lapses (inf if none)."""
        return min((exp - now for _, exp in self._h.values()), default=math.inf)
