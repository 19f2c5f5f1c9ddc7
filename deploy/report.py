"""Metrics and plots of one recorded run (deploy.scenario writes RUN/run.json and RUN/poses.jsonl).

`build_report(run_dir)` computes everything from the run's own data: the coordinator's final status and
event stream, the submission replies, the status samples the runner polled, and the world's pose record.
`write_report(run_dir)` saves report.json and the PNG plots (matplotlib, Agg):

- map.png: the map, each robot's driven path (pose record), pick-up (circle) and delivery (square)
  points labelled with the task id and its delivery time, closures drawn where they were;
- active.png: robots active / resting / failed over time (status samples), plan robots_used, deliveries;
- ruf.png: RUF(n) of the run (share of time with n robots active) for the run's arrival rate.

`python -m deploy.report RUN` rebuilds the report of a run directory.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from shared.maps import OccupancyMap
from shared.paths import oracle_for

OUTCOMES = ("delivered", "late", "failed", "rejected", "unfinished")
CLOCK_SLACK = 1.0  # world seconds


# --- reading ---------------------------------------------------------------------------------------
def load_poses(path: Path) -> list[dict]:
    out: list[dict] = []
    if not Path(path).exists():
        return out
    with open(path) as fh:
        for line in fh:
            line = line.strip()
            if line:
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    continue  # a torn last line when the world was stopped mid-write
    return out


def tracks(poses: list[dict], t0: float = 0.0) -> dict[str, np.ndarray]:
    """robot -> array [k, 3] of (t - t0, x, y) from the pose record."""
    acc: dict[str, list] = {}
    for s in poses:
        for rid, p in s.get("poses", {}).items():
            acc.setdefault(rid, []).append((s["t"] - t0, p[0], p[1]))
    return {rid: np.asarray(v, dtype=float) for rid, v in acc.items()}


def driven(tr: np.ndarray | None, t_from: float = -math.inf, t_to: float = math.inf) -> float:
    """Path length of a track within [t_from, t_to]; steps below 1 mm (jitter of a parked body) are ignored."""
    if tr is None or len(tr) < 2:
        return 0.0
    sel = tr[(tr[:, 0] >= t_from) & (tr[:, 0] <= t_to)]
    if len(sel) < 2:
        return 0.0
    d = np.hypot(np.diff(sel[:, 1]), np.diff(sel[:, 2]))
    return float(d[d > 1e-3].sum())


def _stats(values) -> dict:
    v = np.asarray([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return {"n": 0}
    return {"n": int(v.size), "mean": round(float(v.mean()), 3), "min": round(float(v.min()), 3),
            "p50": round(float(np.percentile(v, 50)), 3), "p95": round(float(np.percentile(v, 95)), 3),
            "max": round(float(v.max()), 3)}


def ruf_from_intervals(intervals: dict[str, list[tuple[float, float]]], t_start: float, t_end: float,
                       n_robots: int | None = None) -> dict[str, float]:
    """RUF(n) in % (paper §4.2): share of [t_start, t_end] during which exactly n robots are active.
    `intervals`: robot -> its active [a, b) intervals. Shares sum to 100."""
    total = t_end - t_start
    if total <= 0:
        return {}
    edges = []
    for ivs in intervals.values():
        for a, b in ivs:
            a, b = max(a, t_start), min(b, t_end)
            if b > a:
                edges += [(a, 1), (b, -1)]
    edges.sort()
    by_n: dict[int, float] = {}
    t, n = t_start, 0
    for x, d in edges:
        if x > t:
            by_n[n] = by_n.get(n, 0.0) + (x - t)
            t = x
        n += d
    if t_end > t:
        by_n[n] = by_n.get(n, 0.0) + (t_end - t)
    top = max(list(by_n) + [n_robots or 0])
    return {str(k): round(100.0 * by_n.get(k, 0.0) / total, 3) for k in range(0, top + 1)}


def _working(s: dict, rid: str) -> bool:
    """Whether a robot counts as active in one status sample: the coordinator's `working` flag (from its
    first start to its last unloading end; resting or driving to the charger is not work), else, for
    runs recorded before that flag existed, mode 'active' and live."""
    if "working" in s:
        return bool(s["working"].get(rid))
    return s["modes"].get(rid) == "active" and s.get("live", {}).get(rid, True)


def intervals_from_samples(samples: list[dict], t_end: float) -> dict[str, list[tuple[float, float]]]:
    """Each robot's active intervals from the runner's status samples, taken piecewise constant from
    one sample to the next."""
    out: dict[str, list] = {}
    open_at: dict[str, float] = {}
    for s in samples:
        t = s["t"]
        for rid in s["modes"]:
            act = _working(s, rid)
            if act and rid not in open_at:
                open_at[rid] = t
            elif not act and rid in open_at:
                out.setdefault(rid, []).append((open_at.pop(rid), t))
    for rid, a in open_at.items():
        out.setdefault(rid, []).append((a, max(a, t_end)))
    return out


# --- the report ------------------------------------------------------------------------------------
def build_report(run_dir: str | Path) -> dict:

    run_dir = Path(run_dir)
    run = json.loads((run_dir / "run.json").read_text())
    scen = run["scenario"]
    status = (run.get("result") or {}).get("status") or {}
    st_tasks = status.get("tasks") or {}
    replies = run.get("replies") or {}
    events = sorted(run.get("events") or [], key=lambda e: e["t"])
    t0 = run.get("t0", 0.0)
    t_end = float((run.get("result") or {}).get("t_end") or (run["samples"][-1]["t"] if run.get("samples") else 0.0))
    robots = {r["id"]: r for r in run["robots"]}

    # tasks and outcomes
    tasks = []
    counts = {k: 0 for k in OUTCOMES}
    offsets = []
    for t in run["tasks"]:
        tid = t["id"]
        rec = st_tasks.get(tid)
        rep = replies.get(tid)
        row = {"id": tid, "submit_at": t["submit_at"], "delivery_time": t["delivery_time"],
               "pickup": list(t["pickup"]), "delivery": list(t["delivery"]), "skills": t["skills"],
               "load_time": t["load_time"], "unload_time": t["unload_time"], "source": t.get("source")}
        if rec is not None:
            state = rec["state"]
            outcome = state if state in ("delivered", "late", "failed", "rejected") else "unfinished"
            actual = rec.get("actual")
            row.update(outcome=outcome, state=state, robot=rec.get("robot"), code=rec.get("code") or "",
                       reason=rec.get("reason") or "",
                       planned={k: (v - t0) for k, v in (rec.get("planned") or {}).items()},
                       actual=None if actual is None else round(actual - t0, 3))
            if outcome == "unfinished":
                row["reason"] = f"still {state} when the run stopped at t = {t_end:.1f} s"
        elif rep is not None and not rep.get("accepted"):
            row.update(outcome="rejected", state="rejected", robot=None, code=rep.get("code") or "",
                       reason=rep.get("reason") or "", actual=None)
        else:
            row.update(outcome="unfinished", state="not submitted" if tid not in run.get("submitted", {}) else
                       "no reply", robot=None, code="", reason="no decision from the coordinator", actual=None)
        if row["actual"] is not None:
            row["lateness"] = round(row["actual"] - t["delivery_time"], 3)
            offsets.append(row["lateness"])
        if rep is not None:
            row["reply"] = {"accepted": rep.get("accepted"), "robot": rep.get("robot"), "t": rep.get("t"),
                            "code": rep.get("code") or ""}
        counts[row["outcome"]] += 1
        tasks.append(row)
    n = len(tasks)
    bins = [-math.inf, -1.0, -0.5, -0.1, 0.1, 0.5, 1.0, 2.0, 5.0, math.inf]
    hist = np.histogram(offsets, bins=bins)[0].tolist() if offsets else [0] * (len(bins) - 1)
    lateness = {"seconds_vs_delivery_time": _stats(offsets), "tolerance_s": 1.0,
                "histogram": [{"from": a, "to": b, "count": c} for a, b, c in zip(bins[:-1], bins[1:], hist)]}

    # robots: driven (pose record), planned (path distances on the robot's inflated map along its executed chain)
    poses = load_poses(run_dir / "poses.jsonl")
    tr = tracks(poses, t0)
    omap = OccupancyMap.load(scen["map"])
    done_by: dict[str, list] = {}
    for row in sorted(tasks, key=lambda r: r["delivery_time"]):
        if row["outcome"] in ("delivered", "late") and row.get("robot"):
            done_by.setdefault(row["robot"], []).append(row)
    samples = run.get("samples") or []
    ivs = intervals_from_samples(samples, t_end)
    rob_rows = []
    for rid, r in robots.items():
        oracle = oracle_for(omap, r["radius"])
        planned = 0.0
        pos = tuple(r["pose"])
        for row in done_by.get(rid, []):
            for p in (tuple(row["pickup"]), tuple(row["delivery"])):
                d = oracle.distance(pos, p)
                planned += d if math.isfinite(d) else 0.0
                pos = p
        failed_at = next((e["t"] for e in events if e["kind"] == "robot_failed" and e["robot"] == rid), None)
        rob_rows.append({
            "id": rid, "class": r.get("class"), "speed": r["speed"], "radius": r["radius"], "skills": r["skills"],
            "start_mode": r["mode"], "tasks_done": [x["id"] for x in done_by.get(rid, [])],
            "driven_m": round(driven(tr.get(rid), 0.0, t_end), 2),
            "planned_chain_m": round(planned, 2),
            "active_s": round(sum(b - a for a, b in ivs.get(rid, [])), 2),
            "failed_at": failed_at,
        })
    # robots over time
    timeline = []
    for s in samples:
        modes = list(s["modes"].values())
        working = sum(_working(s, rid) for rid in s["modes"])
        timeline.append({"t": round(s["t"], 3), "active": working, "rest": modes.count("rest"),
                         "failed": modes.count("failed")})
    plans = [e for e in events if e["kind"] == "plan" and not (e.get("data") or {}).get("error")]
    ruf = ruf_from_intervals(ivs, 0.0, t_end, len(robots)) if t_end > 0 else {}

    # scripted events and how they were handled
    handled = []
    for p in run.get("performed") or []:
        h = dict(p)
        # the runner's clock and the coordinator's are both the world clock, extrapolated in two processes:
        # allow them to differ by a little
        after = [e for e in events if e["t"] >= p["t"] - CLOCK_SLACK]
        if p["kind"] == "kill":
            rid = p.get("robot")
            det = next((e for e in after if e["kind"] == "robot_failed" and e["robot"] == rid), None)
            h["detected_at"] = None if det is None else round(det["t"], 3)
            h["detection_world_s"] = None if det is None else round(det["t"] - p["t"], 3)
            h["detection_detail"] = det["detail"] if det else "no robot_failed event"
            reopened = [e["task"] for e in after if e["kind"] == "task_reopened" and e["robot"] == rid]
            failed = [{"task": e["task"], "reason": e["detail"]} for e in after
                      if e["kind"] == "task_failed" and e["robot"] == rid]
            h["tasks_reopened"] = [{"task": tid, "outcome": next((r["outcome"] for r in tasks if r["id"] == tid), "?"),
                                    "robot": next((r["robot"] for r in tasks if r["id"] == tid), None)}
                                   for tid in reopened]
            h["tasks_failed"] = failed
            nxt = next((e for e in after if e["kind"] == "plan" and det and e["t"] >= det["t"]), None)
            h["replanned_at"] = None if nxt is None else round(nxt["t"], 3)
            h["handled"] = (f"robot {rid} detected failed {h['detection_world_s']} world s after the kill; "
                            f"{len(reopened)} unloaded task(s) reopened and replanned, {len(failed)} loaded task(s) "
                            f"failed" if det else "not detected")
        elif p["kind"] in ("close_road", "open_road"):
            mc = next((e for e in after if e["kind"] == "map_changed"), None)
            h["map_changed_at"] = None if mc is None else round(mc["t"], 3)
            nxt = next((e for e in after if e["kind"] == "plan" and mc and e["t"] >= mc["t"]), None)
            h["replanned_at"] = None if nxt is None else round(nxt["t"], 3)
            if p["kind"] == "close_road":
                until = next((q["t"] for q in run.get("performed") or [] if q["kind"] == "open_road"
                              and q.get("id") == p.get("id")), t_end)
                h["until"] = round(until, 3)
                h["deliveries_while_closed"] = sum(1 for r in tasks if r.get("actual") is not None
                                                   and p["t"] <= r["actual"] <= until)
            h["handled"] = (f"coordinator saw map change ({mc['detail']}) and replanned"
                            if mc and nxt else ("map change seen, no replan after it" if mc else "no map change seen"))
        handled.append(h)

    on_time = counts["delivered"]
    accepted = n - counts["rejected"]
    gen = scen.get("generator")
    rate = gen.get("rate") if gen else None
    report = {
        "scenario": scen["name"], "description": scen.get("description", ""), "file": scen["file"],
        "notes": scen.get("notes", []), "transform": scen.get("transform"), "map": scen["map"],
        "world_speed": scen.get("world_speed"), "speed_factor": scen.get("speed_factor"),
        "arrival_rate": rate,
        "ended": (run.get("result") or {}).get("ended"), "world_duration_s": round(t_end, 2),
        "wall_s": (run.get("result") or {}).get("wall_s"),
        "startup_wall_s": (run.get("result") or {}).get("startup_wall_s"),
        "counts": dict(counts, total=n, sum_ok=sum(counts.values()) == n),
        "on_time_share": round(on_time / n, 4) if n else None,
        "on_time_share_of_accepted": round(on_time / accepted, 4) if accepted else None,
        "lateness": lateness,
        "tasks": tasks,
        "robots": rob_rows,
        "robots_used_max": max([int((e.get("data") or {}).get("robots_used", 0)) for e in plans] + [0]),
        "robots_active_max": max([x["active"] for x in timeline] + [0]),
        "robots_over_time": timeline,
        "plans_robots_used": [{"t": round(e["t"], 3), "robots_used": (e.get("data") or {}).get("robots_used")}
                              for e in plans],
        "distance": {"planned_m": round(sum(r["planned_chain_m"] for r in rob_rows), 2),
                     "driven_m": round(sum(r["driven_m"] for r in rob_rows), 2),
                     "planned_is": "path distances on each robot's inflated map along the chain it delivered "
                                   "(spawn -> P -> D -> P ...), the planner's own metric",
                     "driven_is": "length of each robot's recorded trajectory (world pose record)"},
        "planning": {"plans": len(plans),
                     "solve_ms": _stats([(e.get("data") or {}).get("solve_ms") for e in plans]),
                     "rows_ms": _stats([(e.get("data") or {}).get("rows_ms") for e in plans]),
                     "rounds_missing_agents": sum(1 for e in plans if (e.get("data") or {}).get("missing"))},
        "events": handled,
        "event_counts": (status.get("events") or {}),
        "ruf": {"n_percent": ruf,
                "from": "the coordinator's per-robot working flag (first start to last unloading end) polled every "
                        f"~0.2 s wall ({_resolution(samples)} world s median between samples)",
                "coordinator_fraction_by_active": (status.get("utilisation") or {}).get("fraction_by_active")},
    }
    return report


def _resolution(samples) -> float:
    if len(samples) < 2:
        return float("nan")
    return round(float(np.median(np.diff([s["t"] for s in samples]))), 3)


# --- plots ---------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def map_axes(omap, report: dict, tr: dict, figsize):
    """A figure with the map drawn, zoomed to where the run happened, and one colour per robot."""
    fig, ax = _plt().subplots(figsize=figsize)
    draw_map(ax, omap)
    z = _zoom(report, tr)
    if z:
        x0, y0, x1, y1 = omap.bounds()
        ax.set_xlim(max(x0, z[0]), min(x1, z[2]))
        ax.set_ylim(max(y0, z[1]), min(y1, z[3]))
    rids = [r["id"] for r in report["robots"]]
    return fig, ax, dict(zip(rids, _colors(len(rids))))


def draw_map(ax, omap, alpha: float = 1.0) -> None:
    x0, y0, x1, y1 = omap.bounds()
    ax.imshow(omap.occupied, origin="lower", extent=(x0, x1, y0, y1), cmap="Greys", vmin=0, vmax=1.6,
              alpha=alpha, interpolation="nearest")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _colors(n):
    plt = _plt()
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(i % cmap.N) for i in range(n)]


def _zoom(report, tr) -> tuple[float, float, float, float] | None:
    pts = [p for t in report["tasks"] for p in (t["pickup"], t["delivery"])]
    for v in tr.values():
        if len(v):
            pts += v[:, 1:].tolist()
    if not pts:
        return None
    a = np.asarray(pts)
    return (a[:, 0].min() - 1.5, a[:, 1].min() - 1.5, a[:, 0].max() + 1.5, a[:, 1].max() + 1.5)


def plot_map(report: dict, run_dir: Path, out: Path) -> None:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Rectangle


    plt = _plt()
    omap = OccupancyMap.load(report["map"])
    run = json.loads((run_dir / "run.json").read_text())
    tr = tracks(load_poses(run_dir / "poses.jsonl"), run.get("t0", 0.0))
    t_end = report["world_duration_s"]
    fig, ax, col = map_axes(omap, report, tr, (11, 7.5))
    handles = []
    for r in report["robots"]:
        v = tr.get(r["id"])
        if v is None or len(v) == 0:
            continue
        v = v[(v[:, 0] >= 0) & (v[:, 0] <= t_end)]
        if len(v) == 0:
            continue
        ax.plot(v[:, 1], v[:, 2], "-", color=col[r["id"]], lw=1.4, alpha=0.85)
        ax.plot(v[0, 1], v[0, 2], marker="^", color=col[r["id"]], ms=9, mec="k")
        if r.get("failed_at") is not None:
            ax.plot(v[-1, 1], v[-1, 2], marker="X", color="red", ms=12, mec="k")
        handles.append(Line2D([], [], color=col[r["id"]], marker="^", mec="k",
                              label=f"{r['id']} ({r['class'] or '-'}): {r['driven_m']:.0f} m, "
                                    f"{len(r['tasks_done'])} task(s)"))
    many = len(report["tasks"]) > 12
    for t in report["tasks"]:
        c = {"delivered": "tab:green", "late": "tab:orange", "failed": "tab:red", "rejected": "tab:gray",
             "unfinished": "tab:purple"}[t["outcome"]]
        ax.plot(*t["pickup"], "o", color=c, ms=6, mec="k", mew=0.5)
        ax.plot(*t["delivery"], "s", color=c, ms=7, mec="k", mew=0.5)
        if not many:
            ax.annotate("", t["delivery"], t["pickup"], arrowprops=dict(arrowstyle="->", color=c, lw=0.7, alpha=0.6))
            ax.annotate(f"P{t['id'][1:] if t['id'].startswith('T') else ' ' + t['id']}", t["pickup"], fontsize=7,
                        xytext=(4, 4), textcoords="offset points")
        ax.annotate(f"{t['id']} @{t['delivery_time']:g}s", t["delivery"], fontsize=6.5 if many else 7.5,
                    xytext=(4, -9), textcoords="offset points", color="k")
    for e in report["events"]:
        if e["kind"] == "close_road":
            x0, y0, x1, y1 = e["rect"]
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="red", alpha=0.3, hatch="//"))
            ax.annotate(f"closed {e['t']:.0f}-{e.get('until', t_end):.0f} s", (x0, y1), fontsize=8, color="darkred")
    handles += [Line2D([], [], ls="", marker="o", color="w", mec="k", label="pick-up"),
                Line2D([], [], ls="", marker="s", color="w", mec="k", label="delivery (task @ delivery time)")]
    for k, c in (("delivered", "tab:green"), ("late", "tab:orange"), ("failed", "tab:red"),
                 ("rejected", "tab:gray")):
        if report["counts"][k]:
            handles.append(Line2D([], [], ls="", marker="s", color=c, label=f"{k}: {report['counts'][k]}"))
    ax.legend(handles=handles, fontsize=7.5, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    c = report["counts"]
    ax.set_title(f"{report['scenario']}: driven paths; {c['delivered']}/{c['total']} on time, {c['late']} late, "
                 f"{c['failed']} failed, {c['rejected']} rejected; driven {report['distance']['driven_m']:.0f} m")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_active(report: dict, out: Path) -> None:
    plt = _plt()
    tl = report["robots_over_time"]
    fig, ax = plt.subplots(figsize=(10, 4.2))
    if tl:
        t = [x["t"] for x in tl]
        ax.step(t, [x["active"] for x in tl], where="post", label="active", color="tab:blue", lw=2)
        ax.step(t, [x["rest"] for x in tl], where="post", label="resting", color="tab:green", lw=1.2)
        if any(x["failed"] for x in tl):
            ax.step(t, [x["failed"] for x in tl], where="post", label="failed", color="tab:red", lw=1.2)
    pu = report["plans_robots_used"]
    if pu:
        ax.plot([p["t"] for p in pu], [p["robots_used"] for p in pu], "k.", ms=5, label="robots used by a plan")
    dl = [t["actual"] for t in report["tasks"] if t.get("actual") is not None]
    for x in dl:
        ax.axvline(x, color="tab:gray", lw=0.5, alpha=0.5)
    for e in report["events"]:
        ax.axvline(e["t"], color="red", ls="--", lw=1)
        ax.annotate(e["kind"] + (f" {e.get('robot')}" if e.get("robot") else ""),
                    (e["t"], ax.get_ylim()[1] * 0.95 or 1), rotation=90, fontsize=7, color="red", va="top")
    ax.set_xlabel("world time since start (s)  [grey lines: deliveries]")
    ax.set_ylabel("robots")
    ax.set_xlim(0, max(report["world_duration_s"], 1))
    ax.set_ylim(0, len(report["robots"]) + 0.5)
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(f"{report['scenario']}: robots active over time (max {report['robots_active_max']} active, "
                 f"plans used at most {report['robots_used_max']})")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_ruf(groups: dict[str, dict[str, float]], out: Path, title: str) -> None:
    """Grouped bars: one group per arrival rate (label -> {n: RUF(n) %}), like the paper's figure."""
    plt = _plt()
    ns = sorted({int(k) for g in groups.values() for k in g})
    fig, ax = plt.subplots(figsize=(8.5, 4.2))
    k = len(groups)
    w = 0.8 / max(k, 1)
    x = np.arange(len(ns))
    for i, (label, g) in enumerate(groups.items()):
        vals = [g.get(str(n), 0.0) for n in ns]
        bars = ax.bar(x + (i - (k - 1) / 2) * w, vals, w, label=label)
        for b, v in zip(bars, vals):
            if v >= 0.5:
                ax.annotate(f"{v:.1f}", (b.get_x() + b.get_width() / 2, v), ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x)
    ax.set_xticklabels([str(n) for n in ns])
    ax.set_xlabel("n (robots active at the same time)")
    ax.set_ylabel("RUF(n) (% of the time)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def write_report(run_dir: str | Path, plots: bool = True, out=sys.stdout) -> dict | None:
    run_dir = Path(run_dir)
    try:
        rep = build_report(run_dir)
    except (OSError, KeyError, ValueError) as e:
        print(f"report: cannot build the report of {run_dir}: {e}", file=out)
        return None
    files = {"report": str(run_dir / "report.json")}
    if plots:
        plot_map(rep, run_dir, run_dir / "map.png")
        plot_active(rep, run_dir / "active.png")
        label = (f"Q = {rep['arrival_rate']:g} /s" if rep["arrival_rate"]
                 else f"this run ({rep['counts']['total']} tasks)")
        plot_ruf({label: rep["ruf"]["n_percent"]}, run_dir / "ruf.png", f"{rep['scenario']}: RUF(n) of the run")
        files.update(map=str(run_dir / "map.png"), active=str(run_dir / "active.png"), ruf=str(run_dir / "ruf.png"))
    rep["files"] = files
    (run_dir / "report.json").write_text(json.dumps(rep, indent=1, default=_json_default))
    print(summary(rep), file=out, flush=True)
    return rep


def _json_default(o):
    if isinstance(o, float) and not math.isfinite(o):
        return str(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    return str(o)


def summary(rep: dict) -> str:
    c = rep["counts"]
    lat = rep["lateness"]["seconds_vs_delivery_time"]
    pl = rep["planning"]
    lines = [f"== report {rep['scenario']} ({rep['world_duration_s']:.0f} world s, {rep['wall_s']} s wall, "
             f"world speed {rep['world_speed']}) ==",
             f"tasks {c['total']}: delivered on time {c['delivered']}, late {c['late']}, failed {c['failed']}, "
             f"rejected {c['rejected']}, unfinished {c['unfinished']}  "
             f"(on time {100 * (rep['on_time_share'] or 0):.1f} % of all, "
             f"{100 * (rep['on_time_share_of_accepted'] or 0):.1f} % of accepted)"]
    if lat.get("n"):
        lines.append(f"delivery time offset (actual - due) over {lat['n']} deliveries: mean {lat['mean']:+.2f} s, "
                     f"p50 {lat['p50']:+.2f}, p95 {lat['p95']:+.2f}, max {lat['max']:+.2f} s")
    lines.append(f"robots: at most {rep['robots_active_max']} active (plans used at most {rep['robots_used_max']}); "
                 f"RUF(n) % {rep['ruf']['n_percent']}")
    lines.append(f"distance planned {rep['distance']['planned_m']:.1f} m, driven {rep['distance']['driven_m']:.1f} m")
    if pl["solve_ms"].get("n"):
        lines.append(f"plans {pl['plans']}: solve ms p50 {pl['solve_ms']['p50']} max {pl['solve_ms']['max']}; "
                     f"row collection ms p50 {pl['rows_ms']['p50']} max {pl['rows_ms']['max']}")
    for e in rep["events"]:
        lines.append(f"event {e['kind']} at t={e['t']:.1f} s: {e.get('handled', '')}")
    for t in rep["tasks"]:
        if t["outcome"] in ("failed", "rejected", "unfinished", "late"):
            lines.append(f"  {t['id']} {t['outcome']}: {t.get('reason') or t.get('code')}")
    if rep.get("files"):
        lines.append("files: " + ", ".join(rep["files"].values()))
    return "\n".join(lines)


def main(argv=None) -> int:

    ap = argparse.ArgumentParser(prog="python -m deploy.report", description="Rebuild the report of a run directory.")
    ap.add_argument("run", help="run directory (holds run.json and poses.jsonl)")
    ap.add_argument("--no-plots", action="store_true")
    a = ap.parse_args(argv)
    return 0 if write_report(a.run, plots=not a.no_plots) is not None else 1


if __name__ == "__main__":
    sys.exit(main())
