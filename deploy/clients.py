"""`jitfleet submit`, `jitfleet status`, `jitfleet events`: the coordinator's command-line clients.

Each client opens a Zenoh client session to the router, asks the coordinator (queryables
keys.tasks / keys.status) or listens (keys.events), and says plainly when nothing answers:
"no coordinator answered on <endpoint> within N s" (exit status 1).

Exit status: 0 success (submit: accepted), 1 no coordinator / error reply, 2 usage, 3 task rejected.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import sys
import time
from typing import Any

import zenoh

from deploy.errors import NoAnswer
from shared.bus.errors import BusError
from shared.bus.node import StopFlag
from shared.bus.options import add_auth_argument, point
from shared.bus.session import DEFAULT_ENDPOINT, client_config
from shared.errors import WireError
from shared.keys import DEFAULT_NS, Keys
from shared.msgs_fleet import FleetEvent, StatusQuery, StatusReply, SubmitReply, SubmitTask
from shared.wire import ErrorReply, decode, encode

REJECTED = 3


def _common(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--connect", default=DEFAULT_ENDPOINT, help=f"router endpoint (default {DEFAULT_ENDPOINT})")
    ap.add_argument("--ns", default=DEFAULT_NS, help=f"fleet namespace (default {DEFAULT_NS})")
    add_auth_argument(ap)
    ap.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the coordinator (default 5)")


def _no_answer(args) -> str:
    who = (f" (or the fleet refuses this request to the user of {args.auth})" if getattr(args, "auth", None)
           else "")
    return f"no coordinator answered on {args.connect} within {args.timeout:g} s{who}"


def _open(args):

    try:
        cfg = client_config(args.connect, connect_timeout_ms=max(1, int(args.timeout * 1000)),
                            auth=getattr(args, "auth", None))
    except BusError as e:  # a missing or unreadable auth file
        raise NoAnswer(str(e)) from None
    try:
        return zenoh.open(cfg)
    except Exception as e:  # ZError: no router reachable, or the credentials were refused
        auth = getattr(args, "auth", None)
        why = (f"no router reachable there, or it refused the credentials of {auth}" if auth else
               "no router reachable there, or it is secured and refuses clients without --auth FILE")
        raise NoAnswer(f"{_no_answer(args)} ({why}: {str(e).split(' at ')[0]})") from None


def _ask(session, key: str, payload: bytes, args, *types):
    """One query; the decoded reply of one of `types`, or ErrorReply; NoAnswer if nobody replies in time."""
    deadline = time.monotonic() + args.timeout
    for r in session.get(key, payload=payload, timeout=args.timeout):
        if r.ok is not None:
            try:
                return decode(r.ok.payload.to_bytes(), *types, ErrorReply)
            except WireError as e:
                return ErrorReply(f"unreadable reply: {e}")
        data = r.err.payload.to_bytes()
        try:
            return decode(data, ErrorReply)
        except WireError:
            if time.monotonic() >= deadline - 0.05 or data.strip().lower() == b"timeout":
                raise NoAnswer(_no_answer(args)) from None
            return ErrorReply(data.decode("utf-8", "replace"))
    raise NoAnswer(_no_answer(args))


def _when(text: str) -> tuple[float, bool]:
    rel = text.startswith("+")
    try:
        v = float(text[1:] if rel else text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"a delivery time is seconds (absolute fleet time) or +SECONDS from now, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"a delivery time must be finite, got {text!r}")
    return v, rel


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.2f}"
    return str(v)


# --- submit -------------------------------------------------------------------------------------

def parse_submit(argv):
    ap = argparse.ArgumentParser(prog="jitfleet submit",
                                 description="Submit a task: pick up at PICKUP, deliver at DELIVERY exactly at TIME. "
                                             "Prints the acceptance (robot, planned times) or the reason it was "
                                             "rejected.")
    ap.add_argument("pickup", help="pick-up point X,Y (metres) or a station name of the map (e.g. P00)")
    ap.add_argument("delivery", help="delivery point X,Y (metres) or a station name of the map (e.g. K1)")
    ap.add_argument("time", type=_when, help="delivery time: absolute fleet seconds, or +SECONDS from now")
    ap.add_argument("--load", type=float, default=0.0, help="loading time, s")
    ap.add_argument("--unload", type=float, default=0.0, help="unloading time, s")
    ap.add_argument("--skills", default="", help="comma-separated skills the task needs (e.g. heavy,cold)")
    ap.add_argument("--id", default=None, help="task id (default: the coordinator names it)")
    ap.add_argument("--json", action="store_true", help="print the reply as JSON")
    ap.add_argument("--map", default=None, help="the fleet's map YAML, for station names (default: the bundled map)")
    _common(ap)
    a = ap.parse_args(argv)
    for name in ("pickup", "delivery"):
        try:
            setattr(a, name, station_or_point(getattr(a, name), a.map))
        except ValueError as e:
            ap.error(f"{name}: {e}")
    return a


def station_or_point(v, map_path=None, omap=None) -> tuple[float, float]:
    """'X,Y', [x, y] or a station name of the map (loaded from `map_path`, default the bundled map)."""
    if isinstance(v, (list, tuple)):
        if len(v) == 2 and all(isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a)
                               for a in v):
            return (float(v[0]), float(v[1]))
        raise ValueError(f"a point is [x, y] (two finite numbers), got {v!r}")
    if not isinstance(v, str):
        raise ValueError(f"a point is [x, y] or a station name, got {v!r}")
    if "," in v:
        try:
            return point(v)
        except argparse.ArgumentTypeError as e:
            raise ValueError(str(e)) from None
    if omap is None:
        from shared.maps import OccupancyMap, default_map_path
        omap = OccupancyMap.load(map_path or default_map_path())
    for named in omap.stations.values():
        if v in named:
            return (float(named[v][0]), float(named[v][1]))
    names = sorted(n for named in omap.stations.values() for n in named)
    raise ValueError(f"no station named {v!r} on the map (stations: {', '.join(names[:12])}"
                     f"{', ...' if len(names) > 12 else ''})")


def main_submit(argv=None) -> int:
    args = parse_submit(sys.argv[1:] if argv is None else argv)
    t, rel = args.time
    skills = [s.strip() for s in args.skills.split(",") if s.strip()]
    msg = SubmitTask(args.pickup, args.delivery, t, rel, args.load, args.unload, skills, args.id)
    try:
        s = _open(args)
    except NoAnswer as e:
        print(f"jitfleet submit: {e}", file=sys.stderr)
        return 1
    try:
        rep = _ask(s, Keys(args.ns).tasks, encode(msg), args, SubmitReply)
    except NoAnswer as e:
        print(f"jitfleet submit: {e}", file=sys.stderr)
        return 1
    finally:
        s.close()
    if isinstance(rep, ErrorReply):
        print(f"jitfleet submit: the coordinator refused the request: {rep.reason}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps({"accepted": rep.accepted, "task": rep.task, "robot": rep.robot, "planned": rep.planned,
                          "code": rep.code, "reason": rep.reason}, indent=1))
    elif rep.accepted:
        p = rep.planned
        print(f"accepted {rep.task}: robot {rep.robot}, at pick-up {_fmt(p.get('arrive_pickup'))} s, "
              f"at delivery {_fmt(p.get('arrive_delivery'))} s, deliver {_fmt(p.get('deliver'))} s, "
              f"free {_fmt(p.get('free'))} s")
    else:
        print(f"rejected {rep.task} ({rep.code}): {rep.reason}")
    return 0 if rep.accepted else REJECTED


# --- status -------------------------------------------------------------------------------------

def parse_status(argv):
    ap = argparse.ArgumentParser(prog="jitfleet status",
                                 description="Ask the coordinator for robots, tasks, the last plan, event counts "
                                             "and resource utilisation.")
    ap.add_argument("--json", action="store_true", help="print the whole status as JSON")
    _common(ap)
    return ap.parse_args(argv)


def fetch_status(args) -> StatusReply | ErrorReply:
    s = _open(args)
    try:
        return _ask(s, Keys(args.ns).status, encode(StatusQuery()), args, StatusReply)
    finally:
        s.close()


def status_dict(rep: StatusReply) -> dict[str, Any]:
    """The status as plain data (what `--json` prints and the renderer reads)."""
    return rep.to_dict()


def _table(rows: list[list[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]


def render_status(d: dict) -> str:
    out = [f"fleet time {d['t']:.2f} s"]
    lp = d["last_plan"]
    if lp.get("id") is not None:
        out.append(f"last plan #{lp['id']}: {lp.get('tasks', 0)} open task(s), {lp.get('robots_used', 0)} robot(s) "
                   f"used, rows {_fmt(lp.get('rows_ms'))} ms, solve {_fmt(lp.get('solve_ms'))} ms, "
                   f"missing {', '.join(lp.get('missing') or []) or 'none'}")
        if lp.get("refresh") == "background":
            out.append(f"background full solves: {lp.get('refreshes', 0)} done, {lp.get('refreshes_adopted', 0)} "
                       "of them better than their round's plan and planned from")
        elif lp.get("refresh") == "inline":
            out.append("full solves: every 10th round, in the round (--refresh inline, or the background solver "
                       "stopped: see the coordinator's log)")
    else:
        out.append("no plan yet")
    rows = [["ROBOT", "MODE", "LIVE", "POSE", "CURRENT", "CHAIN", "LAST SEEN"]]
    for rid, r in d["robots"].items():
        pose = "-" if not r.get("pose") else f"({r['pose'][0]:.1f},{r['pose'][1]:.1f})"
        rows.append([rid, r["mode"], "yes" if r["live"] else "no", pose, r.get("current") or "-",
                     ",".join(r.get("chain") or []) or "-", _fmt(r.get("last_seen"))])
    out += [""] + (_table(rows) if len(rows) > 1 else ["no robots"])
    rows = [["TASK", "STATE", "ROBOT", "DELIVER AT", "PLANNED ARRIVAL", "ACTUAL", "REASON"]]
    for tid, t in d["tasks"].items():
        rows.append([tid, t["state"], t.get("robot") or "-", _fmt(t.get("delivery_time")),
                     _fmt((t.get("planned") or {}).get("arrive_delivery")), _fmt(t.get("actual")),
                     t.get("reason") or ""])
    out += [""] + (_table(rows) if len(rows) > 1 else ["no tasks"])
    ev = d["events"]
    out += ["", "events: " + (", ".join(f"{k} {v}" for k, v in ev.items()) or "none")]
    u = d["utilisation"]
    if u:
        frac = ", ".join(f"{n}: {f:.0%}" for n, f in (u.get("fraction_by_active") or {}).items())
        out.append(f"utilisation: mean {u.get('mean_active', 0):.2f} robot(s) active over {_fmt(u.get('seconds'))} s"
                   + (f" (time with n active: {frac})" if frac else ""))
    return "\n".join(out)


def main_status(argv=None) -> int:
    args = parse_status(sys.argv[1:] if argv is None else argv)
    try:
        rep = fetch_status(args)
    except NoAnswer as e:
        print(f"jitfleet status: {e}", file=sys.stderr)
        return 1
    if isinstance(rep, ErrorReply):
        print(f"jitfleet status: the coordinator refused the request: {rep.reason}", file=sys.stderr)
        return 1
    d = status_dict(rep)
    print(json.dumps(d, indent=1) if args.json else render_status(d))
    return 0


# --- events -------------------------------------------------------------------------------------

def parse_events(argv):
    ap = argparse.ArgumentParser(prog="jitfleet events",
                                 description="Stream the fleet's events until Ctrl-C (or --count N).")
    ap.add_argument("--count", type=int, default=None, help="stop after N events")
    ap.add_argument("--json", action="store_true", help="one JSON object per line")
    _common(ap)
    return ap.parse_args(argv)


def render_event(ev: FleetEvent) -> str:
    parts = [f"{ev.t:10.2f}", ev.kind]
    if ev.robot:
        parts.append(f"robot={ev.robot}")
    if ev.task:
        parts.append(f"task={ev.task}")
    if ev.detail:
        parts.append(ev.detail)
    return " ".join(parts)


def main_events(argv=None) -> int:

    args = parse_events(sys.argv[1:] if argv is None else argv)
    stop = StopFlag()
    try:
        s = _open(args)
    except NoAnswer as e:
        print(f"jitfleet events: {e}", file=sys.stderr)
        return 1
    q: queue.Queue[bytes] = queue.Queue()
    try:
        sub = s.declare_subscriber(Keys(args.ns).events, lambda smp: q.put(smp.payload.to_bytes()))
        try:  # is anyone there to produce events?
            _ask(s, Keys(args.ns).status, encode(StatusQuery(detail=False)), args, StatusReply)
        except NoAnswer as e:
            print(f"jitfleet events: {e}", file=sys.stderr)
            return 1
        print(f"streaming events of fleet {args.ns!r} on {args.connect} (Ctrl-C to stop)", file=sys.stderr,
              flush=True)
        n = 0
        while not stop.is_set() and (args.count is None or n < args.count):
            try:
                data = q.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                ev = decode(data, FleetEvent)
            except WireError as e:
                print(f"(unreadable event: {e})", file=sys.stderr)
                continue
            n += 1
            if args.json:
                print(json.dumps({"t": ev.t, "kind": ev.kind, "robot": ev.robot, "task": ev.task,
                                  "detail": ev.detail, "data": ev.data}), flush=True)
            else:
                print(render_event(ev), flush=True)
        sub.undeclare()
    finally:
        s.close()
    return 0


def main(argv=None) -> int:
    print("use `jitfleet submit`, `jitfleet status` or `jitfleet events`", file=sys.stderr)
    return 2
