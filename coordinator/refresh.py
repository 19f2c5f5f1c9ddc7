"""The background full solve (`jitfleet coordinator --refresh background`, the default).

A round with a small change is planned from the last plan (coordinator.solver.replan: milliseconds).
The full solve from scratch is the check on those repairs. It used to run in the round itself every
FULL_REFRESH_EVERY-th round, so that round took the full solve's time (about 0.8-1.1 s of CPU at 400
open tasks of three classes) while every submission waited. Here it runs in one child process
(`python -m coordinator.refresh PARENT_PID`: started with subprocess, niced, killed when its parent dies)
on the problem of each repaired round of REPLAN_FULL_BELOW tasks or more (below, the replan runs the full
solve itself), one at a time, the newest waiting one next (older waiting ones are dropped). When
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
import time
from queue import Empty, SimpleQueue
from typing import IO, Any

from shared.costs import Problem
from shared.plan import Plan

log = logging.getLogger("jitfleet.coordinator")

NICE = 10  # the child's niceness: agents, router and the coordinator's loop go first on a busy machine
HANG_S = 120.0  # one problem taking longer than this: the child is killed and full solves run in the rounds
_HEADER = struct.Struct("!I")


def _write(stream: IO[bytes], obj: Any) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(len(data)))
    stream.write(data)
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
    it is busy); `poll` returns a finished (key, plan, error, cpu_ms) if there is one. The loop thread calls
    everything; a writer thread pickles and writes each problem (5 MB and 12-20 ms at 400 open tasks of
    three classes, more while the niced child is slow to drain the pipe: not the loop's time), a reader
    thread reads the results."""

    def __init__(self, python: str = sys.executable, hang_s: float = HANG_S) -> None:
        self.proc = subprocess.Popen([python, "-m", "coordinator.refresh", str(os.getpid())],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        self.hang_s = hang_s
        self._done: SimpleQueue[tuple[int, Plan | None, str, float] | None] = SimpleQueue()
        self._out: SimpleQueue[tuple[int, Problem, str] | None] = SimpleQueue()
        self._write_error: str | None = None
        self._reader = threading.Thread(target=self._read_results, name="refresh-reader", daemon=True)
        self._writer = threading.Thread(target=self._write_problems, name="refresh-writer", daemon=True)
        self._reader.start()
        self._writer.start()
        self.busy: int | None = None  # the key being solved
        self._busy_since = 0.0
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

    def _write_problems(self) -> None:
        assert self.proc.stdin is not None
        while True:
            item = self._out.get()
            if item is None:
                return
            try:
                _write(self.proc.stdin, item)
            except Exception as e:  # a broken pipe or an unpicklable problem: the loop sees it at its next poll
                self._write_error = f"could not be sent a problem ({type(e).__name__}: {e})"
                return

    def pending(self) -> set[int]:
        """The keys that may still come back: the one being solved and the one waiting."""
        return {k for k in (self.busy, self._next[0] if self._next else None) if k is not None}

    def submit(self, key: int, problem: Problem, method: str) -> None:
        """Solve `problem` from scratch as soon as the child is free (a waiting older one is dropped). Only
        the matrices go: the solver reads nothing else, and its plan is planned again here (rejection
        explanations, the verifier's distance oracles)."""
        if not self.alive:
            return
        problem = dataclasses.replace(problem, oracles=None, first_distance=None, first_late=None)
        if self.busy is None:
            self._send(key, problem, method)
        else:
            self.dropped += self._next is not None
            self._next = (key, problem, method)

    def _send(self, key: int, problem: Problem, method: str) -> None:
        self._out.put((key, problem, method))
        self.busy, self._busy_since = key, time.monotonic()
        self.sent += 1

    def poll(self) -> tuple[int, Plan | None, str, float] | None:
        """A finished solve: (key, plan or None, error text, child CPU ms), or None if none finished. A child
        that died, could not be written to, or is still on one problem after `hang_s` ends the background mode."""
        if self._write_error is not None:
            self._died(self._write_error)
            return None
        try:
            frame = self._done.get_nowait()
        except Empty:
            if self.busy is not None and time.monotonic() - self._busy_since > self.hang_s:
                self.proc.kill()
                self._died(f"was still on one problem after {self.hang_s:.0f} s and was killed")
            return None
        if frame is None:
            try:
                code = self.proc.wait(1.0)
            except subprocess.TimeoutExpired:
                code = None
            self._died(f"exited with code {code}")
            return None
        self.busy = None
        if self._next is not None:
            nxt, self._next = self._next, None
            self._send(*nxt)
        return frame

    def _died(self, why: str) -> None:
        if self.alive and self.proc.poll() == -signal.SIGTERM:  # its process group is stopping, this coordinator too
            log.info("the background solver was stopped (SIGTERM); full solves run in the rounds from now on")
        elif self.alive:
            log.warning("the background solver %s; full solves run in the rounds from now on", why)
        self.alive, self.busy, self._next = False, None, None

    def close(self, timeout: float = 2.0) -> None:
        """Close its stdin (it exits) and reap it; killed if it does not exit within `timeout`."""
        self.alive = False
        self._out.put(None)
        self._writer.join(timeout)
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


def _die_with_parent() -> None:
    """Linux: SIGKILL this process when its parent dies (kill -9 of the coordinator in the middle of a
    solve: without it the child finished that solve first, seconds when niced on a busy machine). The
    signal comes when the parent *thread* that started it ends: the service starts it on its main thread."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def main(argv: list[str] | None = None) -> int:
    """The child: solve each problem read from stdin, write each plan to stdout, until stdin closes."""
    args = sys.argv[1:] if argv is None else argv
    _die_with_parent()
    if args and os.getppid() != int(args[0]):  # the coordinator died before the death signal was armed
        return 0
    from coordinator.solver import solve  # (after: the import takes a while)

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C reaches the whole process group: the parent ends us
    try:
        os.nice(NICE)
    except OSError:
        pass
    src = sys.stdin.buffer
    out = os.fdopen(os.dup(sys.stdout.fileno()), "wb")  # the frames' own channel ...
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())  # ... so that a stray print goes to stderr, not into it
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
