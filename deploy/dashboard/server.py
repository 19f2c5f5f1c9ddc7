"""`jitfleet dashboard`: the operator's live web page and the fleet's HTTP API, in one process.

A client of the fleet's router like the CLI (deploy/dashboard/bridge.py holds the bus side). FastAPI serves:

  GET  /                         the page (static/index.html, app.js, style.css: no build step, no CDN)
  GET  /api/status               the coordinator's whole status (as `jitfleet status --json`)
  GET  /api/robots               robots (status + world pose), a list
  GET  /api/tasks                tasks, a list;   GET /api/tasks/{id}: one task (404 if unknown)
  POST /api/tasks                a scenario's [[tasks]] fields as JSON -> the `jitfleet submit --json` answer
  POST /api/tasks/{id}/cancel    cancel before its pick-up (409 once it is loaded or ended)
  POST /api/robots/{id}/decommission | recommission | clear
  POST /api/roads                {"rect": [x0, y0, x1, y1], "id": optional}  -> the road id
  DELETE /api/roads/{id}         open a closed road
  GET  /api/events               the fleet's events, server-sent events (`event: fleet`)
  GET  /api/live                 what the page reads: snapshots (4 per second) and events, server-sent events
  GET  /api/map, /api/map.png    the map's geometry and stations, and its occupancy as an image
  GET  /docs                     the OpenAPI page (/openapi.json)

Errors are JSON `{"error": text, "field": name-or-null}`: 4xx for a bad request (422 names the field), 404
for an unknown id, 409 for a refused control, 401 without the token, and 503 when the router or the
coordinator does not answer within the timeout (never a hang, never a 500).

It binds 127.0.0.1:8765 by default; any other address needs `--token` (bearer), which the page asks for.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import ipaddress
import math
import os
import sys
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from deploy.clients import station_or_point
from deploy.dashboard.bridge import Bridge, Unavailable
from shared.bus.options import add_bus_arguments, bus_from_args
from shared.bus.session import BusConfig
from shared.errors import ValidationError
from shared.maps import OccupancyMap, default_map_path
from shared.msgs_fleet import (
    ControlAction,
    ControlCode,
    ControlRequest,
    ControlResult,
    ReplyCode,
    SubmitReply,
    SubmitTask,
)
from shared.wire import ErrorReply

STATIC = Path(__file__).parent / "static"
DEFAULT_LISTEN = "127.0.0.1:8765"


class ApiError(Exception):
    def __init__(self, status: int, error: str, field: str | None = None, **extra: Any) -> None:
        super().__init__(error)
        self.status, self.error, self.field, self.extra = status, error, field, extra


class TaskIn(BaseModel):
    """A task as a scenario's [[tasks]] entry: points as [x, y] or a station name of the map."""

    id: str | None = Field(None, description="task id (default: the coordinator names it)")
    pickup: list[float] | str = Field(..., description="[x, y] metres, or a station name (e.g. P00)")
    delivery: list[float] | str = Field(..., description="[x, y] metres, or a station name (e.g. K1)")
    delivery_time: float | str = Field(..., description="fleet seconds, or \"+S\": S seconds from now")
    load_time: float = Field(0.0, ge=0, description="loading time, s")
    unload_time: float = Field(0.0, ge=0, description="unloading time, s")
    skills: list[str] = Field(default_factory=list, description="skills the task needs")


class RoadIn(BaseModel):
    rect: list[float] = Field(..., description="[x0, y0, x1, y1] metres, x0 < x1 and y0 < y1")
    id: str = Field("", description="road id (default: the world names it)")


def _err(status: int, error: str, field: str | None = None, **extra: Any) -> JSONResponse:
    return JSONResponse({"error": error, "field": field, **extra}, status_code=status)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def control_response(rep: ControlResult | ErrorReply, ok_status: int = 200) -> JSONResponse:
    if isinstance(rep, ErrorReply):
        raise ApiError(502, f"the coordinator refused the request: {rep.reason}")
    body = {"ok": rep.ok, "action": rep.action.value, "target": rep.target, "code": rep.code.value,
            "reason": rep.reason, "t": rep.t, "detail": rep.detail}
    if rep.ok:
        return JSONResponse(body, status_code=ok_status)
    status = {ControlCode.NOT_FOUND: 404, ControlCode.INVALID: 422, ControlCode.WORLD: 503}.get(rep.code, 409)
    return JSONResponse({"error": rep.reason, "field": None, **body}, status_code=status)


def make_app(bridge: Bridge, omap: OccupancyMap, token: str | None = None) -> FastAPI:
    @asynccontextmanager
    async def lifespan(app: FastAPI):
        yield
        bridge.close()

    app = FastAPI(title="jitfleet dashboard", version="1", lifespan=lifespan,
                  description="The operator's view of a jitfleet fleet: status, tasks, robots, roads and events. "
                              "Times are fleet (world) seconds, distances metres.")

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, e: ApiError) -> JSONResponse:
        return _err(e.status, e.error, e.field, **e.extra)

    @app.exception_handler(Unavailable)
    async def _unavailable(request: Request, e: Unavailable) -> JSONResponse:
        return _err(503, str(e))

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, e: RequestValidationError) -> JSONResponse:
        errs = e.errors()
        first = errs[0] if errs else {}
        loc = [str(x) for x in first.get("loc", ()) if x not in ("body", "query", "path")]
        field = ".".join(loc) or None
        return _err(422, f"{field or 'body'}: {first.get('msg', 'invalid')}", field,
                    detail=[{"field": ".".join(str(x) for x in d.get("loc", ())[1:]), "msg": d.get("msg")}
                            for d in errs])

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, e: StarletteHTTPException) -> JSONResponse:
        return _err(e.status_code, str(e.detail))

    @app.exception_handler(Exception)
    async def _crash(request: Request, e: Exception) -> JSONResponse:  # never a bare 500 page
        return _err(500, f"internal error: {type(e).__name__}: {e}")

    def auth(request: Request) -> None:
        if token is None:
            return
        got = request.headers.get("authorization", "")
        if got == f"Bearer {token}" or request.query_params.get("token") == token:
            return
        raise ApiError(401, "this dashboard needs its bearer token (Authorization: Bearer TOKEN, or ?token=)")

    api = [Depends(auth)]

    def status() -> dict[str, Any]:
        from shared.msgs_fleet import StatusQuery, StatusReply
        rep = bridge.ask(bridge.keys.status, StatusQuery(), StatusReply)
        if isinstance(rep, ErrorReply):
            raise ApiError(502, f"the coordinator refused the request: {rep.reason}")
        d: dict[str, Any] = rep.to_dict()
        return d

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC / "index.html")

    @app.get("/api/status", dependencies=api, summary="The coordinator's status (as `jitfleet status --json`)")
    def get_status() -> dict[str, Any]:
        return status()

    @app.get("/api/robots", dependencies=api, summary="Every robot: mode, class, task, chain, pose")
    def get_robots() -> list[dict[str, Any]]:
        poses = {r["id"]: r for r in bridge.poses.get("robots", [])}
        return [{"id": rid, **r, "world": poses.get(rid)} for rid, r in status()["robots"].items()]

    @app.get("/api/tasks", dependencies=api, summary="Every task the coordinator knows")
    def get_tasks() -> list[dict[str, Any]]:
        return [{"id": tid, **t} for tid, t in status()["tasks"].items()]

    @app.get("/api/tasks/{task_id}", dependencies=api, summary="One task")
    def get_task(task_id: str) -> dict[str, Any]:
        t = status()["tasks"].get(task_id)
        if t is None:
            raise ApiError(404, f"no task {task_id!r}", "id")
        return {"id": task_id, **t}

    @app.post("/api/tasks", dependencies=api, summary="Submit a task (the `jitfleet submit --json` answer)")
    def post_task(body: TaskIn) -> JSONResponse:
        pts = []
        for name in ("pickup", "delivery"):
            try:
                pts.append(station_or_point(getattr(body, name), omap=omap))
            except ValueError as e:
                raise ApiError(422, f"{name}: {e}", name) from None
        dt, rel = body.delivery_time, False
        if isinstance(dt, str):
            text = dt.strip()
            rel = text.startswith("+")
            try:
                dt = float(text[1:] if rel else text)
            except ValueError:
                raise ApiError(422, f"delivery_time: fleet seconds or \"+S\", got {body.delivery_time!r}",
                               "delivery_time") from None
        if not math.isfinite(dt):
            raise ApiError(422, "delivery_time must be finite", "delivery_time")
        for name in ("load_time", "unload_time"):
            if not math.isfinite(getattr(body, name)):
                raise ApiError(422, f"{name} must be finite", name)
        msg = SubmitTask(pts[0], pts[1], dt, rel, body.load_time, body.unload_time, list(body.skills), body.id)
        rep = bridge.ask(bridge.keys.tasks, msg, SubmitReply, timeout=bridge.timeout + 5.0)
        if isinstance(rep, ErrorReply):
            raise ApiError(502, f"the coordinator refused the request: {rep.reason}")
        out = {"accepted": rep.accepted, "task": rep.task, "robot": rep.robot, "planned": rep.planned,
               "code": rep.code.value, "reason": rep.reason}
        if rep.code == ReplyCode.INVALID:
            field = next((f for f in ("delivery_time", "load_time", "unload_time", "pickup", "delivery", "skills",
                                      "id") if f in rep.reason), None)
            return JSONResponse({"error": rep.reason, "field": field, **out}, status_code=422)
        if rep.code == ReplyCode.DUPLICATE_ID:
            return JSONResponse({"error": rep.reason, "field": "id", **out}, status_code=409)
        if rep.code in (ReplyCode.BUSY, ReplyCode.NOT_READY, ReplyCode.SHUTDOWN):
            return JSONResponse({"error": rep.reason, "field": None, **out}, status_code=503)
        return JSONResponse(out, status_code=201 if rep.accepted else 200)

    def control(action: ControlAction, target: str, rect: list[float] | None = None, ok_status: int = 200):
        rep = bridge.ask(bridge.keys.control, ControlRequest(action, target, list(rect or [])), ControlResult)
        return control_response(rep, ok_status)

    @app.post("/api/tasks/{task_id}/cancel", dependencies=api,
              summary="Cancel a task before its pick-up (409 with code `picked` once loaded)")
    def cancel(task_id: str) -> JSONResponse:
        return control(ControlAction.CANCEL, task_id)

    @app.post("/api/robots/{robot_id}/{action}", dependencies=api,
              summary="decommission | recommission | clear (a failed robot's body)")
    def robot_control(robot_id: str, action: str) -> JSONResponse:
        acts = {"decommission": ControlAction.DECOMMISSION, "recommission": ControlAction.RECOMMISSION,
                "clear": ControlAction.CLEAR}
        if action not in acts:
            raise ApiError(404, f"no robot action {action!r}: one of {sorted(acts)}", "action")
        return control(acts[action], robot_id)

    @app.post("/api/roads", dependencies=api, summary="Close a road (a rectangle); answers its id")
    def close_road(body: RoadIn) -> JSONResponse:
        r = body.rect
        if len(r) != 4 or not all(math.isfinite(v) for v in r) or not (r[0] < r[2] and r[1] < r[3]):
            raise ApiError(422, f"rect: [x0, y0, x1, y1] with x0 < x1 and y0 < y1, got {r}", "rect")
        return control(ControlAction.CLOSE_ROAD, body.id, r, ok_status=201)

    @app.delete("/api/roads/{road_id}", dependencies=api, summary="Open a closed road")
    def open_road(road_id: str) -> JSONResponse:
        return control(ControlAction.OPEN_ROAD, road_id)

    @app.get("/api/map", dependencies=api, summary="The map's size, resolution, origin, stations and closures")
    def get_map() -> dict[str, Any]:
        return {"name": omap.name, "width": omap.width, "height": omap.height, "resolution": omap.resolution,
                "origin": list(omap.origin), "shape": list(omap.shape),
                "stations": {k: {n: list(p) for n, p in v.items()} for k, v in omap.stations.items()},
                "closures": bridge.map}

    png = _map_png(omap)

    @app.get("/api/map.png", include_in_schema=False)
    def get_map_png() -> Response:
        return Response(png, media_type="image/png", headers={"Cache-Control": "max-age=3600"})

    async def stream(request: Request, kinds: set[str], initial: bool) -> Any:
        q = bridge.subscribe()
        try:
            if initial:
                import json
                yield f"event: snapshot\ndata: {json.dumps(bridge.snapshot(), default=str)}\n\n"
                for ev in list(bridge.events)[-50:]:
                    yield f"event: fleet\ndata: {json.dumps(ev, default=str)}\n\n"
            yield ": connected\n\n"
            while True:
                try:
                    text = await asyncio.wait_for(q.get(), timeout=5.0)
                except TimeoutError:
                    if await request.is_disconnected():
                        return
                    yield ": keep-alive\n\n"
                    continue
                if text.split("\n", 1)[0][7:] in kinds:
                    yield text
        finally:
            bridge.unsubscribe(q)

    sse = {"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}

    @app.get("/api/events", dependencies=api, summary="The fleet's events as server-sent events (`event: fleet`)")
    async def events(request: Request) -> StreamingResponse:
        return StreamingResponse(stream(request, {"fleet"}, False), media_type="text/event-stream", headers=sse)

    @app.get("/api/live", dependencies=api, summary="What the page reads: snapshots and events (server-sent)")
    async def live(request: Request) -> StreamingResponse:
        return StreamingResponse(stream(request, {"fleet", "snapshot"}, True), media_type="text/event-stream",
                                 headers=sse)

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    return app


def _map_png(omap: OccupancyMap) -> bytes:
    """The static occupancy as a PNG, row 0 at the top (north up): dark walls on a light floor."""
    import numpy as np
    from PIL import Image
    img = np.where(omap.occupied[::-1], 60, 245).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img, mode="L").save(buf, format="PNG")
    return buf.getvalue()


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="jitfleet dashboard",
                                 description="Serve the live web dashboard and the HTTP API of a running fleet "
                                             "(a client of its router, like the CLI). Open the printed URL.")
    add_bus_arguments(ap)
    ap.add_argument("--listen", default=DEFAULT_LISTEN,
                    help=f"HOST:PORT to serve on (default {DEFAULT_LISTEN}; any non-loopback address needs --token)")
    ap.add_argument("--token", default=os.environ.get("JITFLEET_DASHBOARD_TOKEN"),
                    help="bearer token every API request must carry (the page asks for it); required off loopback "
                         "(default: $JITFLEET_DASHBOARD_TOKEN)")
    ap.add_argument("--map", default=None, help="the fleet's map YAML (default: the bundled warehouse map)")
    ap.add_argument("--timeout", type=float, default=3.0,
                    help="seconds to wait for the coordinator before answering 503 (default 3)")
    a = ap.parse_args(argv)
    host, _, port = a.listen.rpartition(":")
    if not host or not port.isdigit() or not 0 <= int(port) < 65536:
        ap.error(f"--listen is HOST:PORT, got {a.listen!r}")
    a.host, a.port = host.strip("[]"), int(port)
    if not _is_loopback(a.host) and not a.token:
        ap.error(f"listening on {a.host} (not loopback) needs --token: anyone who can reach it could control the fleet")
    if not (a.timeout > 0):
        ap.error(f"--timeout must be > 0, got {a.timeout}")
    return a


def run(a: argparse.Namespace) -> int:
    import uvicorn

    try:
        omap = OccupancyMap.load(Path(a.map) if a.map else default_map_path())
    except (ValidationError, OSError) as e:
        print(f"jitfleet dashboard: {e}", file=sys.stderr)
        return 2
    bus: BusConfig = bus_from_args(a)
    bridge = Bridge(bus, timeout=a.timeout)
    bridge.start()
    app = make_app(bridge, omap, a.token)
    url = f"http://{a.host if ':' not in a.host else '[' + a.host + ']'}:{a.port}/"

    class Server(uvicorn.Server):
        def install_signal_handlers(self) -> None:  # SIGTERM/SIGINT: stop serving, then close the session
            import signal
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, lambda *_: setattr(self, "should_exit", True))

    cfg = uvicorn.Config(app, host=a.host, port=a.port, log_level="warning", timeout_graceful_shutdown=1,
                         access_log=False)
    server = Server(cfg)

    async def serve() -> None:
        task = asyncio.create_task(server.serve())
        while not server.started:
            if task.done():
                break
            await asyncio.sleep(0.05)
        if server.started:
            print(f"dashboard {url}", file=sys.stderr, flush=True)
            print(f"READY dashboard url={url} connect={bus.connect} ns={bus.ns} pid={os.getpid()}", flush=True)
        await task

    try:
        asyncio.run(serve())
    finally:
        bridge.close()
    return 0 if server.started else 1


def main(argv: list[str] | None = None) -> int:
    return run(parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
