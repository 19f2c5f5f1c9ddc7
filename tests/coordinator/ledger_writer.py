"""A ledger writer for the crash test (tests/coordinator/test_ledger_crash.py), run as a child process.

    python -m tests.coordinator.ledger_writer LEDGER FIRST SEED

Writes forever: new tasks (ids w<FIRST>, w<FIRST+1>, ...) in batches of random size, each batch also moving
some earlier tasks one step along STEPS (a change of robot among them). After each `save` returns it
prints one line per record in the batch, `ACK <id> <step>`, and flushes: what it printed is what the
coordinator would have answered, so it must survive a SIGKILL at any point.
"""

from __future__ import annotations

import random
import sys

from coordinator.ledger import Ledger
from coordinator.records import TaskRec, TaskState
from shared.model import Task

# The only order in which a task's record changes here; the test reads an index into it from ACK lines.
STEPS = [(TaskState.ACCEPTED, None), (TaskState.PLANNED, "A"), (TaskState.PLANNED, "B"), (TaskState.STARTED, "B"),
         (TaskState.DELIVERED, "B")]


def record(n: int, step: int) -> TaskRec:
    state, robot = STEPS[step]
    task = Task(f"w{n}", (float(n % 7), 1.0), (2.0, float(n % 5)), 100.0 + n, 0.5, 0.5)
    return TaskRec(task, state, robot, {"deliver": 100.0 + n} if robot else {}, accepted_at=float(n), plan_id=n)


def main(argv: list[str]) -> int:
    path, first, seed = argv[0], int(argv[1]), int(argv[2])
    rng = random.Random(seed)
    led = Ledger(path)
    step = {}  # task number -> its step
    n = first
    while True:
        batch = []
        for _ in range(rng.randint(1, 12)):
            step[n] = 0
            batch.append(n)
            n += 1
        movable = [k for k, s in step.items() if s + 1 < len(STEPS)]
        for k in rng.sample(movable, min(len(movable), rng.randint(0, 6))):
            if k not in batch:
                step[k] += 1
                batch.append(k)
        led.save([record(k, step[k]) for k in batch])
        sys.stdout.write("".join(f"ACK w{k} {step[k]}\n" for k in batch))
        sys.stdout.flush()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
