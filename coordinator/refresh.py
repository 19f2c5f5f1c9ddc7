"""The background full solve (`jitfleet coordinator --refresh background`, the default).

A round with a small change is planned from the last plan (coordinator.solver.replan: milliseconds).
The full solve from scratch is the check on those repairs. It used to run in the round itself every
FULL_REFRESH_EVERY-th round, so that round took the full solve's time (about 0.8-1.1 s of CPU at 400
open tasks of three classes) while every submission waited. Here it runs in one child process
(`python -m coordinator.refresh`, niced, started with subprocess) on the problem of each repaired round,
one at a time, the newest waiting one next (older waiting ones are dropped: they are out of date). When
its plan scores better than the plan the round published, the coordinator plans a new round from it
(rounds.py, Trigger.REFRESH). The child only computes: it has no Zenoh session and no ledger; a plan from
it is verified in the round like every other plan before it is published.

Frames on the pipes are pickles, length-prefixed: (key, Problem, method) in; (key, Plan | None, error) out.
The child exits when its stdin closes.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import pickle
import signal
import struct
import subprocess
import sys
import threading
from queue import Empty, SimpleQueue
from typing import IO, Any

from shared.costs import Problem
from shared.plan import Plan

log = logging.getLogger("jitfleet.coordinator")

NICE = 10  # the child's niceness: agents, router and the coordinator's loop go first on a busy machine
_HEADER = struct.Struct("!I")


def _write(stream: IO[bytes], obj: Any) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(len(data)) + data)
    stream.flush()


def _read(stream: IO[bytes]) -> Any | None:
    """The next frame, or None at the end of the stream."""
    head = stream.read(_HEADER.size)
    if len(head) < _HEADER.size:
        return None
    (n,) = _HEADER.unpack(head)
    data = stream.read(n)
    if len(data) < n:
        return None
    return pickle.loads(data)


class BackgroundSolver:
    """The child process and its two pipes. `submit` hands it a problem (or keeps it as the next one while
    it is busy); `poll` returns a finished (key, plan, error, cpu_ms) if there is one. Not thread-safe: the
    coordinator's loop thread calls everything but the reader thread."""

    def __init__(self, python: str = sys.executable) -> None:
        self.proc = subprocess.Popen([python, "-m", "coordinator.refresh"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE)
        self._done: SimpleQueue[tuple[int, Plan | None, str, float] | None] = SimpleQueue()
        self._reader = threading.Thread(target=self._read_results, name="refresh-reader", daemon=True)
        self._reader.start()
        self.busy: int | None = None  # the key being solved
        self._next: tuple[int, Problem, str] | None = None
        self.alive = True
        self.sent = 0
        self.dropped = 0  # problems replaced by a newer one before the child took them

    def _read_results(self) -> None:
        assert self.proc.stdout is not None
        while True:
            try:
                frame = _read(self.proc.stdout)
            except Exception:  # a torn frame: the child died mid-write
                frame = None
            self._done.put(frame)
            if frame is None:
                return

    def submit(self, key: int, problem: Problem, method: str) -> None:
        """Solve `problem` from scratch as soon as the child is free (a waiting older one is dropped). Its
        distance oracles stay here: the solver reads only the matrices (the verifier reads the oracles)."""
        if not self.alive:
            return
        problem = dataclasses.replace(problem, oracles=None)
        if self.busy is None:
            self._send(key, problem, method)
        else:
            self.dropped += self._next is not None
            self._next = (key, problem, method)

    def _send(self, key: int, problem: Problem, method: str) -> None:
        assert self.proc.stdin is not None
        try:
            _write(self.proc.stdin, (key, problem, method))
        except (OSError, pickle.PicklingError, TypeError) as e:  # never a crash of the round that asked
            self._died(f"could not be sent a problem ({type(e).__name__}: {e})")
            return
        self.busy = key
        self.sent += 1

    def poll(self) -> tuple[int, Plan | None, str, float] | None:
        """A finished solve: (key, plan or None, error text, child CPU ms), or None if none finished."""
        try:
            frame = self._done.get_nowait()
        except Empty:
            return None
        if frame is None:
            self._died(f"exited with code {self.proc.poll()}")
            return None
        self.busy = None
        if self._next is not None:
            nxt, self._next = self._next, None
            self._send(*nxt)
        return frame

    def _died(self, why: str) -> None:
        if self.alive and self.proc.poll() == -signal.SIGTERM:  # its process group is stopping, this coordinator too
            log.info("the background solver was stopped (SIGTERM)")
        elif self.alive:
            log.warning("the background solver %s; full solves run in the rounds from now on", why)
        self.alive, self.busy, self._next = False, None, None

    def close(self, timeout: float = 2.0) -> None:
        """Close its stdin (it exits) and reap it; killed if it does not exit within `timeout`."""
        self.alive = False
        try:
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:  # in the middle of a solve: nothing of it is needed
            self.proc.kill()
            self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()


def main(argv: list[str] | None = None) -> int:
    """The child: solve each problem read from stdin, write each plan to stdout, until stdin closes."""
    import time

    from coordinator.solver import solve

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C reaches the whole process group: the parent ends us
    try:
        os.nice(NICE)
    except OSError:
        pass
    src, out = sys.stdin.buffer, sys.stdout.buffer
    while True:
        frame = _read(src)
        if frame is None:
            return 0
        key, problem, method = frame
        c0 = time.process_time()
        try:
            plan, err = solve(problem, method, check=False), ""
        except Exception as e:  # reported to the parent, which keeps its own plan
            plan, err = None, f"{type(e).__name__}: {e}"
        try:
            _write(out, (key, plan, err, (time.process_time() - c0) * 1e3))
        except BrokenPipeError:
            return 0


if __name__ == "__main__":
    sys.exit(main())
