"""Planning rounds (DESIGN §1, shared/msgs_fleet.py): request rows, assemble, solve, verify, apply.

    rnd = rounds.begin_round(now, wall, speed, map_version)   # -> Round with .request, or None
    rounds.add_rows(cost_rows, wall)                          # per agent; error text for bad rows
    if rounds.round_ready(wall): res = rounds.finish_round(now, wall, omap)   # -> RoundResult

`now` and `t_ref` are fleet (world) seconds, `wall` monotonic wall seconds: the row deadline and the
planning delay (`delay_wall`, an EWMA) are wall time; `t_ref` projects the delay into world time at the
world's speed. A plan never drops an accepted task to admit a new one (`_protect_accepted`), and one that
no longer fits the task book when it is ready (`_stale`) is discarded and replanned.
"""

from __future__ import annotations

import logging
from typing import Any, Protocol

from coordinator.assembly import assemble, row_length, subproblem
from coordinator.outbox import Outbox
from coordinator.records import (
    COMMITTED,
    OPEN,
    Pending,
    Round,
    RoundResult,
    Settings,
    TaskRec,
    TaskState,
    Trigger,
    as_point,
)
from coordinator.registry import Registry
from coordinator.solver import replan, solve
from coordinator.solver.incremental import REPLAN_FULL_BELOW, grew, saves_robot
from coordinator.solver.incremental import plan_score as _score
from coordinator.taskbook import TaskBook
from shared.costs import Problem, build_problem
from shared.maps import OccupancyMap
from shared.model import Mode, Robot, RobotClass, Task
from shared.msgs_fleet import Assignment, CostRows, EventKind, PlanRequest, ReplyCode, SubmitReply, TaskTable
from shared.plan import Plan, RejectCode, Rejection
from shared.verify import PlanRejected, TaskTimes, Verdict, verify

__all__ = ["Round", "RoundResult", "Rounds"]  # the records re-exported: results are read with the rounds

log = logging.getLogger("jitfleet.coordinator")

# Rounds whose change since the last plan is at most one task (new or gone) and one robot (gone or new),
# beyond the chain heads robots started, are planned from the last plan (coordinator.solver.replan);
# a round whose repair used more robots or rejected more than the last plan also solves from scratch,
# and the better plan is kept; so does one after a task left the plan whose repair likely keeps a robot
# that a full solve would free (incremental.saves_robot). The full solve as the periodic refresh: with a
# background solver (coordinator/refresh.py, `--refresh background`) on every repaired round's problem off
# the loop, adopted by a new round when it is better; without one (`--refresh inline`), every
# FULL_REFRESH_EVERY-th round is solved from scratch in the round. Every plan is verified before it is applied.
FULL_REFRESH_EVERY = 10
GONE = frozenset({TaskState.CANCELLED, TaskState.FAILED, TaskState.REJECTED})  # left a plan, not by being started
REFRESH_MIN_GAIN = 0.001  # a background full solve with the same fleet is adopted if 0.1 % shorter or more


class Refresher(Protocol):
    """A full solve off the loop (coordinator/refresh.py's BackgroundSolver)."""

    alive: bool

    def submit(self, key: int, problem: Problem, method: str) -> None: ...

    def pending(self) -> set[int]: ...

    def poll(self) -> tuple[int, Plan | None, str, float] | None: ...


class Rounds:
    """The round in flight (`round`), plan ids, the planning-delay estimate and the last plan's summary."""

    def __init__(self, cfg: Settings, registry: Registry, book: TaskBook, out: Outbox, first_plan_id: int,
                 initial_delay: float | None) -> None:
        self.cfg = cfg
        self.registry = registry
        self.book = book
        self.out = out
        self.round: Round | None = None
        self.next_plan_id = first_plan_id
        self.delay_wall = cfg.row_deadline * 0.5 if initial_delay is None else initial_delay  # EWMA, wall s
        self.last_plan: dict[str, Any] = {}
        self.stale_rows = 0
        self.discarded_rounds = 0
        self._retries = 0
        self._verdict: tuple[Plan, Problem, Verdict] | None = None  # of the last _solve
        self._last: Plan | None = None  # the last plan applied, for incremental replans
        self._since_full = 0  # rounds planned incrementally since the last full solve
        self.refresher: Refresher | None = None  # set by the service (--refresh background)
        self._sent: dict[int, tuple[int, int, int, float]] = {}  # plan id -> score of the plan the refresh is for
        self._better: Plan | None = None  # a background full solve that beat its round's plan, for the next round
        self._adopting: Plan | None = None  # the one the round in flight plans from: kept if that round is discarded
        self.refreshes = 0  # background full solves finished
        self.refreshes_adopted = 0  # ... that beat their round's plan (and started a round)
        self._repaired = False  # whether the last _solve's plan was a repair of the last plan
        self.omap: OccupancyMap | None = None  # the map of the round being finished

    # --- starting a round ------------------------------------------------------------------------------
    def t_ref(self, now: float, speed: float) -> float:
        """The reference time of a plan started now: now + the expected planning delay in world time."""
        return now + self.delay_wall * (speed if speed > 0 else 1.0)

    @staticmethod
    def shards(classes: dict[str, RobotClass], m: int) -> dict[str, list[int]]:
        """Each class's subsequent rows 0..m-1 dealt round-robin among that class's agents (sorted ids)."""
        by_class: dict[RobotClass, list[str]] = {}
        for rid in sorted(classes):
            by_class.setdefault(classes[rid], []).append(rid)
        out: dict[str, list[int]] = {rid: [] for rid in classes}
        for agents in by_class.values():
            for k in range(m):
                out[agents[k % len(agents)]].append(k)
        return out

    def wants_round(self) -> bool:
        """No round in flight, and a trigger or a waiting submission."""
        return self.round is None and bool(self.out.triggers or self.book.pending)

    def begin_round(self, now: float, wall: float, speed: float, map_version: int) -> Round | None:
        """Start a round if one is wanted: open tasks and waiting submissions, every candidate robot."""
        if not self.wants_round():
            return None
        t_ref = self.t_ref(now, speed)
        pending = self.book.take_pending()
        tasks = self.book.open_tasks() + [p.task for p in pending]
        cands = self.registry.candidates()
        avail = {r.id: self.registry.availability(r, t_ref, self.book.task_of(r.committed)) for r in cands}
        robots = {}
        for r in cands:
            s, a = r.spec, avail[r.id]
            assert s is not None  # candidates have registered
            robots[r.id] = Robot(r.id, as_point(a.pose), s.speed, s.radius, frozenset(s.skills), Mode(a.mode), a.time)
        shards = self.shards({r.id: r.robot_class() for r in cands}, len(tasks))
        pid = self.next_plan_id
        self.next_plan_id += 1
        req = PlanRequest(pid, t_ref, self.cfg.row_deadline, map_version, self.cfg.speed_factor,
                          TaskTable.of(tasks), avail, shards)
        self.round = Round(pid, req, tasks, robots, set(robots), {}, pending, wall, wall + self.cfg.row_deadline,
                           set(self.out.triggers))
        self.out.triggers.clear()
        return self.round

    # --- rows --------------------------------------------------------------------------------------------
    def add_rows(self, rows: CostRows, wall: float) -> str | None:
        """Rows from one agent. Returns an error text for stale, unexpected or malformed rows."""
        rnd = self.round
        if rnd is None or rows.plan_id != rnd.plan_id:
            self.stale_rows += 1
            cur = rnd.plan_id if rnd else "none"
            return f"rows from {rows.robot} for stale plan {rows.plan_id} (current {cur})"
        if rows.robot not in rnd.robots:
            return f"rows from {rows.robot!r}, which is not a candidate of plan {rnd.plan_id}"
        if rows.robot in rnd.lost:
            return f"rows from {rows.robot}, which failed during plan {rnd.plan_id}"
        m, n = len(rnd.tasks), row_length(rows.first)
        if n != m or row_length(rows.first_distance) != m or row_length(rows.first_late) != m:
            return f"rows from {rows.robot} for plan {rnd.plan_id}: first row has {n} entries, need {m}"
        want = set(rnd.request.shards.get(rows.robot, []))
        for k, row in rows.rows.items():
            if k not in want:
                return f"rows from {rows.robot} for plan {rnd.plan_id}: row {k} is not in its shard"
            if row_length(row) != m:
                return f"rows from {rows.robot} for plan {rnd.plan_id}: row {k} has {row_length(row)} entries, need {m}"
        if rows.map_version != rnd.request.map_version:
            return (f"rows from {rows.robot} for map version {rows.map_version}, plan {rnd.plan_id} is for "
                    f"{rnd.request.map_version}: left out")
        rnd.rows[rows.robot] = rows
        return None

    def robot_lost(self, rid: str) -> None:
        """A candidate of the round in flight failed: its rows are no longer awaited (or used)."""
        if self.round is not None and rid in self.round.robots:
            self.round.lost.add(rid)
            self.round.expected.discard(rid)

    def round_ready(self, wall: float) -> bool:
        """Every expected agent answered, or the row deadline (wall seconds) passed."""
        rnd = self.round
        return rnd is not None and (rnd.expected <= set(rnd.rows) or wall >= rnd.deadline_wall)

    # --- the background refresh ---------------------------------------------------------------------------
    def background(self) -> bool:
        """Whether full solves run off the loop (a live background solver, lexicographic method)."""
        return self.refresher is not None and self.refresher.alive and self.cfg.method == "lexicographic"

    def refresh_mode(self) -> str:
        """What checks the repairs (the status's `refresh`): "background", "inline" (every FULL_REFRESH_EVERY-th
        round from scratch: `--refresh inline`, or the background solver stopped), or "none" (a method
        without repairs: every round is solved from scratch)."""
        if self.cfg.method != "lexicographic":
            return "none"
        return "background" if self.background() else "inline"

    def poll_refresh(self) -> bool:
        """Take a finished background full solve, if any: one that beats the plan of its round
        (`adopts`) is kept for the next round, which this starts (Trigger.REFRESH). Returns whether."""
        got = self.refresher.poll() if self.refresher is not None else None
        if got is None:
            return False
        key, plan, err, cpu_ms = got
        self.refreshes += 1
        sent = self._sent.pop(key, None)  # (it holds only keys that may come back: see finish_round)
        if plan is None:
            log.warning("background full solve for plan %d failed: %s", key, err)
            return False
        if sent is None or not adopts(_score(plan), sent):
            log.debug("background full solve for plan %d (%.0f ms CPU): no better", key, cpu_ms)
            return False
        log.info("background full solve for plan %d (%.0f ms CPU) beats it: %d robot(s), %.1f m, against %d, %.1f m; "
                 "replanning from it", key, cpu_ms, plan.robots_used, plan.total_distance, sent[1], sent[3])
        self._better = plan
        self.refreshes_adopted += 1
        self.out.trigger(Trigger.REFRESH)
        return True

    def _keep_adopting(self) -> None:
        """The round that planned from a background full solve was not applied: keep that plan for the next
        round, unless a newer one landed meanwhile (it was solved on a later problem)."""
        if self._adopting is not None and self._better is None:
            self._better = self._adopting
        self._adopting = None

    # --- solving -----------------------------------------------------------------------------------------
    def _incremental(self, problem: Problem, rnd: Round) -> bool:
        """Whether this round may be planned from the last plan (FULL_REFRESH_EVERY)."""
        last = self._last
        if last is None or self.cfg.method != "lexicographic":
            return False
        if not self.background() and self._since_full >= FULL_REFRESH_EVERY - 1:
            return False
        if Trigger.MAP_CHANGE in rnd.triggers:
            return False  # every cost changed
        ids = {t.id for t in problem.tasks}
        planned = {t for chain in last.chains.values() for t in chain} | {r.task for r in last.rejected}
        started = {chain[0] for chain in last.chains.values() if chain}  # robots take their chain heads
        tasks = len(ids - planned) + len(planned - ids - started)
        robots = {r.id for r in problem.robots}
        before = set(last.chains) | set(last.rest)
        return tasks <= 1 and len(robots ^ before) <= 1

    def _may_save_robot(self, plan: Plan, problem: Problem) -> bool:
        """After a task of the last plan left it other than by being started (cancelled, failed, rejected):
        whether the repair `plan` likely keeps a robot a full solve would free (`saves_robot`, ~0.13 s at 400
        open tasks of three classes). Below REPLAN_FULL_BELOW tasks the replan ran the full solve itself."""
        if len(problem.tasks) < REPLAN_FULL_BELOW or self._last is None:
            return False
        ids = {t.id for t in problem.tasks}
        left = any(tid not in ids and ((rec := self.book.tasks.get(tid)) is None or rec.state in GONE)
                   for chain in self._last.chains.values() for tid in chain)
        return left and saves_robot(plan, problem)

    def _solve(self, problem: Problem, rnd: Round, omap: OccupancyMap | None, warm: bool = False) -> Plan:
        """Solve and verify once; the verdict (its times) is kept for _apply, which needs the same walk.
        With `warm`, a round with a small change is planned from the last plan (`_incremental`)."""
        better, self._better = self._better, None
        if better is not None:  # this round plans from it: a round it triggered is no longer needed
            self.out.triggers.discard(Trigger.REFRESH)
            self._adopting = better
        try:
            if warm and self._incremental(problem, rnd):
                assert self._last is not None
                plan = replan(problem, self._last, self.cfg.method, check=False)
                if better is not None:  # a background full solve beat the last plan: start from it too
                    other = replan(problem, better, self.cfg.method, check=False)
                    if _better(other, plan):
                        other.notes.append("planned from the background full solve")
                        plan = other
                self._repaired = True
                if grew(plan, problem, self._last) or self._may_save_robot(plan, problem):
                    # the check: a full solve, the better plan kept
                    full = solve(problem, self.cfg.method, check=False)
                    self._repaired = not _better(full, plan)
                    plan = plan if self._repaired else full
                    self._since_full = 0
                else:
                    self._since_full += 1
            else:
                plan = solve(problem, self.cfg.method, check=False)
                self._repaired = False
                self._since_full = 0 if warm else self._since_full
            if not self._repaired:  # a full solve here: what the background solver may still return is older
                self._sent.clear()
            verdict = verify(plan, problem)
            if not verdict.ok:
                raise PlanRejected(verdict)
            self._verdict = (plan, problem, verdict)
            return plan
        except PlanRejected as e:
            self._repaired = False  # (its problem, from the agents' rows, is not one to solve again)
            self._sent.clear()
            log.warning("plan %d from agents' rows failed verification (%s); recomputing every row locally",
                        rnd.plan_id, e)
            local = build_problem(problem.robots, rnd.tasks, rnd.request.t_ref, omap, self.cfg.speed_factor)
            return solve(local, self.cfg.method)

    def _verified(self, plan: Plan, problem: Problem) -> Verdict:
        """The verifier's verdict on (plan, problem): the one _solve kept if it is for these, else a new walk."""
        kept, self._verdict = self._verdict, None
        if kept is not None and kept[0] is plan and kept[1] is problem:
            return kept[2]
        return verify(plan, problem)

    def _stale(self, rnd: Round, plan: Plan) -> str:
        """Why the plan no longer fits the task book (tasks committed or closed meanwhile), or ''."""
        pending = {p.task.id for p in rnd.pending}
        for rid in rnd.robots:
            rr = self.registry.robots.get(rid)
            if rr is not None and rr.decommissioned:
                return f"{rid} was decommissioned during the round"
        for t in rnd.tasks:
            if t.id in pending:
                continue
            rec = self.book.tasks.get(t.id)
            if rec is None or rec.state in OPEN:
                continue
            if rec.state in COMMITTED and rec.robot is not None:
                chain = plan.chains.get(rec.robot, [])
                if chain and chain[0] == t.id:
                    continue  # the robot started its own first task: splice it off
            return f"{t.id} became {rec.state.value} ({rec.robot}) during the round"
        return ""

    def _protect_accepted(self, plan: Plan, problem: Problem, rnd: Round,
                          omap: OccupancyMap | None) -> tuple[Plan, Problem]:
        """Never drop an accepted task to admit a new one: if the plan does, admit new ones one by one."""
        pending = [p.task.id for p in rnd.pending]
        rejected = {r.task for r in plan.rejected}
        dropped = rejected - set(pending)
        if not pending or not dropped or not (set(pending) - rejected):
            return plan, problem
        base_cols = [j for j, t in enumerate(problem.tasks) if t.id not in set(pending)]
        sub = subproblem(problem, base_cols)
        best_plan, best_problem = self._solve(sub, rnd, omap), sub
        floor = {r.task for r in best_plan.rejected}
        cols = list(base_cols)
        index = {t.id: j for j, t in enumerate(problem.tasks)}
        for tid in pending:
            trial_cols = cols + [index[tid]]
            trial = subproblem(problem, trial_cols)
            tp = self._solve(trial, rnd, omap)
            if not ({r.task for r in tp.rejected} - {tid}) - floor and tid not in {r.task for r in tp.rejected}:
                cols, best_plan, best_problem = trial_cols, tp, trial
        kept = {problem.tasks[j].id for j in cols}
        extra = [Rejection(tid, RejectCode.FLEET_BUSY,
                           "accepting it would make already accepted task(s) "
                           f"{', '.join(sorted(dropped))} impossible") for tid in pending if tid not in kept]
        best_plan.rejected = list(best_plan.rejected) + extra
        return best_plan, best_problem

    # --- finishing a round -------------------------------------------------------------------------------
    def finish_round(self, now: float, wall: float, omap: OccupancyMap | None) -> RoundResult:
        """Assemble, solve and apply the round in flight; a stale plan is discarded (replanned next)."""
        rnd = self.round
        assert rnd is not None
        self.omap = omap  # the map of this round's decisions (explanations of unreachable tasks)
        rows_ms = (wall - rnd.started_wall) * 1e3
        result = RoundResult(rnd.plan_id, None, None, [], rows_ms=rows_ms)
        try:
            problem, missing, local = assemble(rnd, omap, self.cfg.speed_factor)
            result.missing, result.local_rows = missing, local
            plan, problem = self._protect_accepted(self._solve(problem, rnd, omap, warm=True), problem, rnd, omap)
        except Exception as e:  # a bug or an inconsistent input must not lose the submissions
            log.exception("plan %d failed", rnd.plan_id)
            result.error = f"planning failed: {e}"
            self.round = None
            self._keep_adopting()
            for p in rnd.pending:
                result.replies.append((p.token, SubmitReply(False, p.task.id, f"internal error: {e}",
                                                            ReplyCode.INTERNAL)))
            self.out.event(now, EventKind.PLAN, detail=result.error, plan_id=rnd.plan_id, error=True)
            return result
        result.solve_ms = plan.solve_ms
        stale = self._stale(rnd, plan)
        if stale:
            self.round = None
            self.discarded_rounds += 1
            self._keep_adopting()  # the next round (STALE_PLAN) plans from it instead
            self.book.requeue_first(rnd.pending)  # decided by the next round
            self.out.trigger(Trigger.STALE_PLAN)
            result.discarded, result.error = True, f"plan {rnd.plan_id} discarded: {stale}"
            log.info(result.error)
            return result
        result.plan = plan
        result.assignment = self._apply(plan, problem, rnd, missing, now, result, wall)
        self._last, self._adopting = plan, None
        if (self._repaired and self.background() and rnd.triggers != {Trigger.REFRESH}
                and len(problem.tasks) >= REPLAN_FULL_BELOW):
            # (a round that only adopted a refresh is not checked again: a full solve started it; below
            # REPLAN_FULL_BELOW tasks the replan ran the full solve itself and kept the better plan)
            assert self.refresher is not None
            self.refresher.submit(rnd.plan_id, problem, self.cfg.method)
            live = self.refresher.pending()  # only these can still come back
            self._sent = {k: v for k, v in self._sent.items() if k in live}
            self._sent[rnd.plan_id] = _score(plan)
        alpha = self.cfg.alpha
        elapsed = wall - rnd.started_wall + plan.solve_ms / 1e3
        self.delay_wall = (1 - alpha) * self.delay_wall + alpha * elapsed
        self.last_plan = {"id": rnd.plan_id, "t_ref": rnd.request.t_ref, "tasks": len(rnd.tasks),
                          "robots_used": plan.robots_used, "missing": missing, "solve_ms": round(plan.solve_ms, 3),
                          "rows_ms": round(rows_ms, 3), "local_rows": local,
                          "rejected": len([r for r in plan.rejected if r.task not in result.deferred]),
                          "deferred": list(result.deferred),
                          "triggers": sorted(t.value for t in rnd.triggers), "method": plan.method,
                          "candidates": len(rnd.robots), "expected_delay_s": round(self.delay_wall, 4)}
        self.round = None
        return result

    def _defer(self, p: Pending, missing: list[str], wall: float | None) -> bool:
        """Keep an undecided submission for the next round when agents that could serve it were missing."""
        if not missing or p.retries >= self.cfg.retry_limit:
            return False
        if wall is not None and wall - p.wall > self.cfg.submit_timeout:  # as expire_pending: more than the timeout
            return False
        if not any(self.registry.may_serve(rid, p.task) for rid in missing):
            return False
        p.retries += 1
        self.book.requeue(p)
        self.out.trigger(Trigger.RETRY)
        log.info("submission %s deferred to the next round (%d/%d): agents %s missing", p.task.id, p.retries,
                 self.cfg.retry_limit, ", ".join(missing))
        return True

    def _apply(self, plan: Plan, problem: Problem, rnd: Round, missing: list[str], now: float,
               result: RoundResult, wall: float | None = None) -> Assignment:
        """Make the verified plan the book's and the robots' state; the Assignment to publish."""
        times = self._verified(plan, problem).times
        self.registry.mark_util(now)
        deferred = self._decide(plan, problem, rnd, missing, now, result, wall, times)
        chains = {rid: [x for x in chain if self.book.tasks[x].state in OPEN]  # splice off the committed head
                  for rid, chain in plan.chains.items()}
        first, nxt, rest = self.registry.take_plan(chains, plan.rest, rnd.robots, missing, rnd.plan_id, now)
        named = set(first.values()) | set(nxt) | set(nxt.values())
        n_rej = len([r for r in plan.rejected if r.task not in deferred])
        more = f", {len(deferred)} deferred to the next round" if deferred else ""
        msgs = TaskTable.of([t for t in rnd.tasks if t.id in named])
        self.out.event(now, EventKind.PLAN, detail=f"plan {rnd.plan_id}: {len(rnd.tasks)} open task(s), "
                       f"{plan.robots_used} robot(s), {n_rej} rejected{more}, missing {missing or 'none'}",
                       plan_id=rnd.plan_id, robots_used=plan.robots_used, missing=missing, deferred=deferred,
                       solve_ms=round(plan.solve_ms, 3), rows_ms=round(result.rows_ms, 3))
        out_of_service = [r.id for r in self.registry.robots.values() if r.decommissioned and r.live]
        return Assignment(rnd.plan_id, rnd.request.t_ref, first, nxt, msgs,
                          [r for r in plan.activated if r in first], sorted({*rest, *out_of_service}), missing,
                          self.book.held(), dict(self.registry.releases))

    def _decide(self, plan: Plan, problem: Problem, rnd: Round, missing: list[str], now: float,
                result: RoundResult, wall: float | None, times: dict[str, TaskTimes]) -> list[str]:
        """Each task of the round: a submission accepted, rejected or deferred (replied to in `result`); an
        accepted task planned, kept accepted (agents missing, no robot) or failed. Returns the deferred ids."""
        pending = {p.task.id: p for p in rnd.pending}
        rej = {r.task: r for r in plan.rejected}
        robot_of = plan.robot_of()
        deferred: list[str] = []
        retry = False  # some accepted task could not be decided because agents were missing
        for t in rnd.tasks:
            planned = {k: round(getattr(times[t.id], k), 3) for k in ("arrive_pickup", "arrive_delivery",
                                                                     "deliver", "free")} if t.id in times else {}
            if t.id in pending:
                p = pending[t.id]
                if t.id not in robot_of and self._defer(p, missing, wall):
                    deferred.append(t.id)
                    result.deferred.append(t.id)
                    continue  # maybe rejected only because agents were missing: decided by the next round
                if not problem.robots:
                    why = ("no robot is available (none registered and live)" if not missing else
                           f"no agent answered in time (missing: {', '.join(missing)})")
                    self.book.reject(t, Rejection(t.id, RejectCode.INFEASIBLE, why), now, code="no_robots")
                    result.replies.append((p.token, self.book.reply_for(self.book.tasks[t.id])))
                    continue
                if t.id in robot_of:
                    self.book.accept(t, robot_of[t.id], planned, now, rnd.plan_id)
                else:
                    r = rej.get(t.id) or Rejection(t.id, RejectCode.INFEASIBLE, "no plan could include it")
                    self.book.reject(t, self.book.explain_cut(t, r, self.omap), now)
                result.replies.append((p.token, self.book.reply_for(self.book.tasks[t.id])))
                continue
            rec = self.book.tasks[t.id]
            if rec.state in COMMITTED:  # started its own first task meanwhile: spliced off below
                self.book.change(rec, rec.state, planned=planned or rec.planned)
                continue
            if t.id in robot_of:
                self.book.change(rec, TaskState.PLANNED, robot=robot_of[t.id], planned=planned, plan_id=rnd.plan_id,
                                 reason="")
            else:
                retry = self._undecided(rec, rej.get(t.id), t, problem, missing, now) or retry
        if retry and self._retries < self.cfg.retry_limit:
            self._retries += 1  # one retry round per round, however many tasks it kept
            self.out.trigger(Trigger.RETRY)
        if not missing:
            self._retries = 0
        return deferred

    def _undecided(self, rec: TaskRec, r: Rejection | None, t: Task, problem: Problem, missing: list[str],
                   now: float) -> bool:
        """An accepted task the plan left out: kept accepted, or failed. True if kept for a retry."""
        reason = r.reason if r else "no plan could include it"
        if missing and (self._retries < self.cfg.retry_limit or
                        any(self.registry.may_serve(rid, t) for rid in missing)):
            # Maybe only because agents were missing (late, or their rows were for another map
            # version; even all of them): keep it accepted. Retried at once a few times; after
            # that the next trigger replans it, and check_overdue ends it if no plan ever can.
            # An accepted task is never failed just because its robots answered late.
            self.book.change(rec, TaskState.ACCEPTED, robot=None, planned={})
            return True
        if not problem.robots:  # no robot at all (e.g. just after a restart): wait for one
            self.book.change(rec, TaskState.ACCEPTED, robot=None, planned={}, reason="waiting for a robot")
        else:
            self.book.change(rec, TaskState.FAILED, robot=None, planned={}, code=r.code.value if r else "infeasible",
                             reason=f"no longer feasible: {reason}")
            self.out.event(now, EventKind.TASK_FAILED, None, t.id, rec.reason)
        return False


def adopts(full: tuple[int, int, int, float], plan: tuple[int, int, int, float]) -> bool:
    """Whether a full solve scoring `full` replaces a published plan scoring `plan` (rejections, robots,
    woken robots, distance): fewer of the first three, or as many and REFRESH_MIN_GAIN shorter. (The
    margin keeps two plans that differ by rounding from replacing each other round after round.)"""
    if full[:3] != plan[:3]:
        return full[:3] < plan[:3]
    return full[3] < plan[3] * (1 - REFRESH_MIN_GAIN)


def _better(a: Plan, b: Plan) -> bool:
    """Whether plan a beats b lexicographically: rejections, robots, woken robots, distance."""
    return _score(a) < _score(b)
