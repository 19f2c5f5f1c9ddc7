"""deploy.process.Child.stop ends the whole tree: the child's process group and its children's own sessions."""

from __future__ import annotations

import os
import sys
import time

from deploy.process import Child

# A parent that ignores SIGTERM (an overrunning launcher) with one child in its group and one in its own
# session (as the launcher starts its processes); it prints their pids and its READY-free marker.
PARENT = r"""
import signal, subprocess, sys, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
loop = [sys.executable, "-c", "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(600)"]
same = subprocess.Popen(loop)
own = subprocess.Popen(loop, start_new_session=True)
print("pids", same.pid, own.pid, flush=True)
time.sleep(600)
"""

POLITE = r"""
import subprocess, sys, time
kid = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"], start_new_session=True)
print("pids", kid.pid, flush=True)
time.sleep(600)
"""


def gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] == "Z"  # a zombie waiting for its reaper
    except OSError:
        return True


def wait_gone(pids, timeout=10.0) -> list[int]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        left = [p for p in pids if not gone(p)]
        if not left:
            return []
        time.sleep(0.05)
    return [p for p in pids if not gone(p)]


def test_stop_kills_the_group_and_the_childrens_sessions_of_a_child_that_ignores_sigterm():
    c = Child("parent", [sys.executable, "-c", PARENT])
    pids = []
    try:
        line = c.wait_for(lambda ln: ln.startswith("pids "), 30)
        pids = [int(x) for x in line.split()[1:]]
        assert os.getpgid(pids[0]) == c.pid and os.getpgid(pids[1]) != c.pid  # the premise
        t0 = time.monotonic()
        rc = c.stop(grace=1.0)
        assert rc == -9 and time.monotonic() - t0 < 8
        assert wait_gone([c.pid] + pids) == []
    finally:
        for p in pids:
            if not gone(p):
                os.kill(p, 9)


def test_stop_also_ends_the_children_of_a_child_that_exits_on_sigterm():
    c = Child("polite", [sys.executable, "-c", POLITE])
    pids = []
    try:
        pids = [int(c.wait_for(lambda ln: ln.startswith("pids "), 30).split()[1])]
        assert c.stop(grace=5.0) == -15  # it exits on SIGTERM
        assert wait_gone(pids) == []  # and its child in its own session got one too
    finally:
        for p in pids:
            if not gone(p):
                os.kill(p, 9)
