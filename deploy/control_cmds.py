"""`jitfleet cancel|decommission|recommission|clear|road`: an operator's controls, sent to the coordinator's
control queryable (keys.control, `ControlRequest` -> `ControlResult`; the rules in coordinator/controls.py).

Exit status: 0 done, 1 no coordinator / error reply, 2 usage, 3 refused (the reason is printed).
"""

from __future__ import annotations

import argparse
import json
import sys

from deploy.clients import REJECTED, NoAnswer, _ask, _common, _open
from shared.keys import Keys
from shared.msgs_fleet import ControlAction, ControlRequest, ControlResult
from shared.wire import ErrorReply, encode

HELP = {
    "cancel": ("ID", "task", "Cancel a task before its pick-up: it is dropped from the plan and its robot replanned. "
               "Once the item is on board the request is refused (a loaded item is delivered)."),
    "decommission": ("ID", "robot", "Take a robot out of service: its unloaded tasks are replanned for the others, "
                     "it delivers an item it carries and then takes no work."),
    "recommission": ("ID", "robot", "Put a decommissioned robot back in service."),
    "clear": ("ID", "robot", "Clear a failed robot once a person has removed it: its body leaves the world and the "
              "robot the fleet."),
}


def send(args, req: ControlRequest) -> ControlResult | ErrorReply:
    """Send one control request; NoAnswer when no coordinator answers in time."""
    s = _open(args)
    try:
        return _ask(s, Keys(args.ns).control, encode(req), args, ControlResult)
    finally:
        s.close()


def result_dict(r: ControlResult) -> dict:
    return {"ok": r.ok, "action": r.action.value, "target": r.target, "code": r.code.value, "reason": r.reason,
            "t": r.t, "detail": r.detail}


def _run(prog: str, args, req: ControlRequest) -> int:
    try:
        rep = send(args, req)
    except NoAnswer as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 1
    if isinstance(rep, ErrorReply):
        print(f"{prog}: the coordinator refused the request: {rep.reason}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(result_dict(rep), indent=1))
    elif rep.ok:
        print(rep.reason)
    else:
        print(f"refused ({rep.code.value}): {rep.reason}")
    return 0 if rep.ok else REJECTED


def _one(action: str, argv) -> int:
    metavar, what, text = HELP[action]
    ap = argparse.ArgumentParser(prog=f"jitfleet {action}", description=text)
    ap.add_argument("id", metavar=metavar, help=f"the {what} id")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    _common(ap)
    a = ap.parse_args(sys.argv[1:] if argv is None else argv)
    return _run(f"jitfleet {action}", a, ControlRequest(ControlAction(action), a.id))


def main_cancel(argv=None) -> int:
    return _one("cancel", argv)


def main_decommission(argv=None) -> int:
    return _one("decommission", argv)


def main_recommission(argv=None) -> int:
    return _one("recommission", argv)


def main_clear(argv=None) -> int:
    return _one("clear", argv)


def _rect(text: str) -> list[float]:
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 4 or not (v[0] < v[2] and v[1] < v[3]):
        raise argparse.ArgumentTypeError(f"a road is X0,Y0,X1,Y1 with X0 < X1 and Y0 < Y1 (metres), got {text!r}")
    return v


def main_road(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="jitfleet road", description="Close a road (a rectangle of the map) or open "
                                 "a closed one by its id. The world closes it, every robot replans around it.")
    sub = ap.add_subparsers(dest="op", required=True)
    c = sub.add_parser("close", help="close the rectangle X0,Y0,X1,Y1 (prints the road id)")
    c.add_argument("rect", type=_rect, help="X0,Y0,X1,Y1 in metres")
    c.add_argument("--id", default="", help="name the road (default: the world names it)")
    o = sub.add_parser("open", help="open a closed road by its id")
    o.add_argument("id", help="the road id (`jitfleet road close` printed it)")
    for p in (c, o):
        p.add_argument("--json", action="store_true", help="print the result as JSON")
        _common(p)
    a = ap.parse_args(sys.argv[1:] if argv is None else argv)
    if a.op == "close":
        req = ControlRequest(ControlAction.CLOSE_ROAD, a.id, a.rect)
    else:
        req = ControlRequest(ControlAction.OPEN_ROAD, a.id)
    return _run("jitfleet road", a, req)


def main(argv=None) -> int:
    print("use `jitfleet cancel`, `decommission`, `recommission`, `clear` or `road`", file=sys.stderr)
    return 2
