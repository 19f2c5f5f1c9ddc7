"""Starting and stopping jitfleet processes: the launcher's and the integration tests' side.

(The processes' own side, the stop flag and the readiness line, is in shared/bus/node.py.)

- `Child`: a subprocess started with `subprocess.Popen` (never fork after opening Zenoh) whose stdout
  is read by a thread, so that callers can wait for its readiness line with a deadline, and which is
  stopped with SIGTERM, then SIGKILL after a grace period.
"""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time

from shared.bus.node import READY


class Child:
    """A child process whose output lines are collected; `wait_ready` waits for its READY line."""

    def __init__(self, name: str, args: list[str], env: dict | None = None, cwd: str | None = None,
                 echo: bool = False) -> None:
        self.name = name
        self.args = args
        self.lines: list[str] = []
        self._q: queue.Queue[str | None] = queue.Queue()
        self.echo = echo
        full_env = dict(os.environ)
        full_env.setdefault("PYTHONUNBUFFERED", "1")
        if env:
            full_env.update(env)
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env=full_env, cwd=cwd, start_new_session=True, bufsize=1)
        self._reader = threading.Thread(target=self._read, daemon=True, name=f"read-{name}")
        self._reader.start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _read(self) -> None:
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self.lines.append(line)
            self._q.put(line)
            if self.echo:
                print(f"[{self.name}] {line}", file=sys.stderr, flush=True)
        self._q.put(None)

    def wait_for(self, predicate, timeout: float) -> str:
        """The first new output line satisfying `predicate`; TimeoutError or RuntimeError if none comes."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"{self.name}: no matching line within {timeout:g} s; last output: "
                                   f"{self.lines[-5:]}")
            try:
                line = self._q.get(timeout=left)
            except queue.Empty:
                continue
            if line is None:
                raise RuntimeError(f"{self.name} exited with {self.proc.wait()} before the expected line; "
                                   f"last output: {self.lines[-10:]}")
            if predicate(line):
                return line

    def wait_ready(self, timeout: float = 20.0) -> str:
        return self.wait_for(lambda ln: ln.startswith(READY), timeout)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            os.kill(self.proc.pid, sig)

    def stop(self, grace: float = 5.0) -> int:
        """SIGTERM to its process group and to the group of every descendant (a launcher's children run in
        their own sessions), wait up to `grace` seconds for all of them, then SIGKILL every group left.

        The descendants are found (from /proc) before anything is signalled: once the child exits, its
        children are re-parented and could no longer be told from any other process."""
        # Its own group (start_new_session: pgid = pid) even when it has exited: children may remain in it.
        groups = {self.proc.pid} | (_groups_of_tree(self.proc.pid) if self.alive() else set())
        for g in groups:
            _killpg(g, signal.SIGTERM)
        deadline = time.monotonic() + grace
        try:
            self.proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
        while groups and time.monotonic() < deadline and any(_group_alive(g) for g in groups):
            time.sleep(0.05)  # polling the other groups' exit: no handle to wait on
        for g in groups:
            if _group_alive(g):
                _killpg(g, signal.SIGKILL)
        if self.proc.poll() is None:
            self.proc.wait(5)
        self._reader.join(2)
        return self.proc.returncode


def _killpg(group: int, sig: int) -> None:
    try:
        os.killpg(group, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _proc_stat(pid: int) -> tuple[str, int, int] | None:
    """(state, parent pid, process group) of a live process from /proc, None if there is none."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            data = fh.read()
    except OSError:
        return None
    fields = data[data.rindex(")") + 2:].split()  # after "pid (comm) "
    return fields[0], int(fields[1]), int(fields[2])


def _all_pids() -> list[int]:
    try:
        return [int(p) for p in os.listdir("/proc") if p.isdigit()]
    except OSError:
        return []


def _groups_of_tree(root: int) -> set[int]:
    """The process groups of `root` and of all its descendants (Linux /proc; elsewhere root's group)."""
    try:
        groups = {os.getpgid(root)}
    except ProcessLookupError:
        return set()
    children: dict[int, list[int]] = {}
    stats = {}
    for pid in _all_pids():
        st = _proc_stat(pid)
        if st is not None:
            stats[pid] = st
            children.setdefault(st[1], []).append(pid)
    todo = [root]
    while todo:
        for c in children.get(todo.pop(), []):
            groups.add(stats[c][2])
            todo.append(c)
    return groups


def _group_alive(group: int) -> bool:
    """Some non-zombie process is still in `group`."""
    try:
        os.killpg(group, 0)
    except (ProcessLookupError, PermissionError):
        return False
    return any((st := _proc_stat(pid)) is not None and st[2] == group and st[0] != "Z" for pid in _all_pids())


def python_module(module: str, *args: str) -> list[str]:
    """The argv that runs `python -m module args...` with this interpreter."""
    return [sys.executable, "-m", module, *args]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for a router endpoint)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
