"""The one home of the Zenoh session plumbing every jitfleet process uses.

- `session`: the client and router configs (`BusConfig`, `client_config`, `router_config`, `open_session`).
- `node`: the process's life on the bus (`StopFlag`, `ready`, `Node`, `run_node`, typed `decoder`).
- `options`: the command-line options every process shares (`--connect`, `--ns`) and argparse converters.

The rest of `shared/` never imports Zenoh; the three processes and the launcher use it through here.
"""
