"""Clocks. Whenever a world runs, the fleet's time is the world's simulated clock, never the wall.

`WorldClock` is fed the world's clock samples (t_world, speed factor) by whoever subscribes to them and
extrapolates between samples with the wall clock times the speed factor. `WallClock` is for a fleet
without a world. Both are pure (no transport): processes update them from their own subscriptions.
"""

from __future__ import annotations

import threading
import time


class WallClock:
    """Monotonic wall time in seconds from `start` (default 0), for a fleet without a world."""

    def __init__(self, start: float | None = None) -> None:
        self._t0 = time.monotonic()
        self._start = 0.0 if start is None else start

    def now(self) -> float:
        """Seconds since construction, plus `start`."""
        return self._start + (time.monotonic() - self._t0)

    @property
    def speed(self) -> float:
        """Clock seconds per wall second: always 1."""
        return 1.0

    def synced(self) -> bool:
        """Always True: the wall clock needs no samples."""
        return True


class WorldClock:
    """World time from the latest clock sample, extrapolated at the sample's speed factor."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._t: float | None = None  # world time of the last sample
        self._wall = 0.0  # monotonic time it arrived
        self._speed = 1.0  # world seconds per wall second (measured by the world)

    def update(self, t_world: float, speed: float) -> None:
        """Take a clock sample: world time `t_world` (s) and world seconds per wall second `speed`."""
        with self._lock:
            self._t, self._wall, self._speed = float(t_world), time.monotonic(), float(speed)

    def synced(self) -> bool:
        """True once a sample has arrived."""
        return self._t is not None

    @property
    def speed(self) -> float:
        """World seconds per wall second, from the latest sample (1.0 before any)."""
        return self._speed

    def now(self) -> float:
        """World time in seconds, extrapolated from the latest sample; 0.0 before any."""
        with self._lock:
            if self._t is None:
                return 0.0
            return self._t + (time.monotonic() - self._wall) * self._speed

    def wait_until_synced(self, timeout: float) -> bool:
        """Block (polling every 10 ms) until a sample arrives or `timeout` wall seconds pass; True if synced."""
        deadline = time.monotonic() + timeout
        while not self.synced():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True
