"""`jitfleet`: one command, one subcommand per job. Each subcommand lives in its own module's main(argv)."""

from __future__ import annotations

import importlib
import sys

# name -> (module, one-line help). Modules are imported only when their subcommand runs.
COMMANDS: dict[str, tuple[str, str]] = {
    "plan": ("deploy.plan_cmd", "plan one instance file offline and print the chains"),
    "demo": ("deploy.demo", "run the whole fleet locally on the bundled warehouse and write a report"),
    "up": ("deploy.launcher", "start router, world, coordinator and one agent per robot from a fleet TOML"),
    "router": ("deploy.router", "run a Zenoh router (a Python session in router mode)"),
    "secrets": ("deploy.secrets_cmd", "make a fleet's credentials, access rules and TLS certificates"),
    "world": ("sim2d.server", "run the sim2d Pymunk world as a Zenoh process"),
    "coordinator": ("coordinator.service", "run the coordinator (task intake, ledger, planning, status)"),
    "agent": ("robot_agent.agent", "run one robot agent"),
    "submit": ("deploy.clients", "submit a task to the coordinator and print its acceptance or rejection"),
    "status": ("deploy.clients", "query the coordinator's status"),
    "events": ("deploy.clients", "stream the fleet's events"),
    "cancel": ("deploy.control_cmds", "cancel a task before its pick-up"),
    "decommission": ("deploy.control_cmds", "take a robot out of service (its tasks are replanned)"),
    "recommission": ("deploy.control_cmds", "put a decommissioned robot back in service"),
    "clear": ("deploy.control_cmds", "clear a failed robot's body from the world and the fleet"),
    "road": ("deploy.control_cmds", "close a road (a rectangle) or open one by its id"),
    "dashboard": ("deploy.dashboard.server", "serve the live web dashboard and the HTTP API"),
    "scenario": ("deploy.scenario", "run a scenario TOML (fleet, tasks or a generator, scripted events)"),
    "ruf": ("deploy.ruf", "the paper's resource-utilisation study over several arrival rates"),
    "replay": ("deploy.replay", "render a recorded run to an animated GIF or MP4"),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: jitfleet COMMAND [ARGS...]", "",
             "Online pick-up and just-in-time delivery for a heterogeneous robot fleet.", "", "commands:"]
    for name, (_module, text) in COMMANDS.items():
        lines.append(f"  {name.ljust(width)}  {text}")
    lines += ["", "`jitfleet COMMAND --help` explains each command."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"jitfleet: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    entry = getattr(module, f"main_{name}", None) or module.main
    return int(entry(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
