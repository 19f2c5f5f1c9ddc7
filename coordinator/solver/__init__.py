"""PJITD solvers: pure functions over a `Problem`'s matrices (no transport, physics or storage).

Methods
- `lexicographic` (default): one assignment per robot class with an activation weight on every robot
  row (and a larger one on rest robots): fewest rejections, then fewest robots, then fewest woken
  robots, then least distance.
- `dream`: the paper's Algorithm 1: solve with the active robots, count the kappa assignments, wake that
  many rest robots nearest to those pick-ups, solve again, rest the robots left without work.
- `milp`: the exact integer program with per-class flow conservation (scipy.optimize.milp / HiGHS), in
  two stages (robots, then distance): the certificate for heterogeneous fleets.

Heterogeneous fleets. The paper's literal rows, one subsequent row per (class, task) in one assignment,
let a class-B row follow a task that a class-A robot executes, which orphans tasks
(`literal_orphans` measures it). Here every chain is built inside one class: tasks are labelled with a
class, each class is solved exactly on its own tasks (one assignment), and the labels are searched:
- starts: simple packings, the flow-Lagrangian labels (small instances) and the coverage Lagrangian
  (`_coverage_lagrangian`: a price per flexible task decouples the classes into exact assignments;
  labels recovered by class priority orders and ranked by class covers, i.e. minimum path covers
  from maximum matchings, ~20x cheaper than an assignment); it also gives a lower bound
  (`coverage_bound`);
- at the fleet found, the distance Lagrangian (`_distance_lagrangian`): coverage and the fleet size
  priced in distance units, the classes decoupled into sparse matchings; its labels close most of
  what the moves below leave (at 400 tasks 3-5 % above the MILP before it, 0.4-0.6 % with it); its
  steps go on while it has found nothing better (without that, 1 in 8 full solves of the bench's
  400-task stream stopped 1-4 % above the plan the repairs held; most now reach it);
- cheap moves priced from the matrices and confirmed by exact class solves: fleet-reducing moves and
  ejections on the covers, relocation by cheapest insertion, and tail exchanges between chains of
  different classes (2-opt* across classes, which also merges two chains);
- an exact descent (moves ranked by their priced change) and a seeded iterated local search, within
  a budget of class solves, so the plan is deterministic.

Warehouse scale (`windows`): above WINDOWS_ABOVE tasks the same search runs on windows of tasks in
delivery-time order, chained like the one-class rolling horizon: a window's rows are the chain ends
before it (free rows: extending a chain costs no robot), the robots whose chains start in or after
it, and unused robots only where the chains cannot do a task (the nearest ones); its columns are its
tasks and the heads of the chains that reach past it, held to their class. Each class's robots for
the tasks only it can do (the cover of those tasks) are prepaid, so early windows do not trade them
for distance. Budgets are per window, so time grows linearly with the tasks.

Incremental replans (`incremental.replan`): the previous plan's chains are taken onto the changed
problem as far as its matrices allow, and only the windows around the change are re-solved, starting
from the previous labels; a lost robot's chain goes whole to the nearest unused robot of its class.
The caller checks a repair with a full solve at once when it grew (`grew`), or when, after a task left
the plan, a few iterations of the coverage Lagrangian say a full solve would free a robot the repair's
moves cannot (`saves_robot`).

Modules, in import order: `params` (shared constants), `assignment` (one class's exact assignment,
`ClassSolution`), `horizon` (rolling horizon), `classsolve` (`solve_class`, memoised per-class solves),
`labelsearch`, `lagrangians`, `windows` (the windowed search and its chains), `heterogeneous` (starts,
search schedule, `coverage_bound`), `explanations`, `literal` (`literal_orphans`), `milp` (the exact
integer program), `planner` (`solve`), `incremental` (`replan`).
"""

from coordinator.errors import SolveError
from coordinator.solver.assignment import ClassSolution
from coordinator.solver.classsolve import solve_class
from coordinator.solver.explanations import explain
from coordinator.solver.heterogeneous import coverage_bound
from coordinator.solver.horizon import solve_class_horizon
from coordinator.solver.incremental import replan
from coordinator.solver.literal import literal_orphans
from coordinator.solver.planner import METHODS, solve

__all__ = ["METHODS", "ClassSolution", "SolveError", "coverage_bound", "explain", "literal_orphans", "replan",
           "solve", "solve_class", "solve_class_horizon"]
