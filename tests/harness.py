"""Drive robots in a pure World with Followers, no transport: the loop the tests and the benchmark share.

Each control period every robot that has a follower gets a command computed from the world's poses
(its own pose and velocity, its neighbours' poses and velocities), as an agent would from the poses
message, then the world steps once.
"""

from __future__ import annotations

from robot_agent.avoidance import Neighbour
from robot_agent.follower import Follower
from sim2d.world import World


def neighbours_of(world: World, rid: str, poses: dict, sense: float = 4.0) -> list[Neighbour]:
    x, y = poses[rid][0], poses[rid][1]
    out = []
    s2 = sense * sense
    for oid, (ox, oy, ovx, ovy) in poses.items():
        if oid == rid:
            continue
        if (ox - x) ** 2 + (oy - y) ** 2 <= s2:
            out.append(Neighbour(ox, oy, ovx, ovy, world.robots[oid].spec.radius, oid))
    return out


def control_tick(world: World, followers: dict[str, Follower]) -> None:
    """Compute and apply one command per follower (from one snapshot of poses), then step the world."""
    poses = world.poses()
    cmds = {}
    for rid, f in followers.items():
        if rid not in poses or world.robots[rid].failed:
            continue
        x, y, vx, vy = poses[rid]
        cmds[rid] = f.command((x, y), (vx, vy), neighbours_of(world, rid, poses), world.time)
    for rid, (vx, vy) in cmds.items():
        world.set_velocity(rid, vx, vy)
    world.step()


def drive_until_done(world: World, followers: dict[str, Follower], t_max: float) -> bool:
    """Run control ticks until every follower is done or `t_max` simulated seconds pass."""
    while world.time < t_max:
        if all(f.done for f in followers.values()):
            return True
        control_tick(world, followers)
    return all(f.done for f in followers.values())
