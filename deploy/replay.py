"""`jitfleet replay RUN [--out FILE.gif|.mp4] [--fps N] [--speedup N]`: animate a recorded run.

Reads RUN/poses.jsonl (the world's pose record), RUN/run.json and RUN/report.json (written by
`jitfleet scenario` / `jitfleet demo`) and renders the map, each robot as a disc of its radius with a short
trail (a cross once it failed), each task's pick-up (circle) and delivery (square) from the moment it was
submitted, coloured by its final outcome and labelled with its delivery time, closed roads while closed,
and the world clock in the top right corner. GIF with matplotlib's pillow writer; MP4 needs ffmpeg.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from deploy.report import load_poses, map_axes, tracks
from shared.maps import OccupancyMap

OUTCOME_COLOR = {"delivered": "tab:green", "late": "tab:orange", "failed": "tab:red", "rejected": "tab:gray",
                 "unfinished": "tab:purple"}


def render(run_dir, out=None, fps: int = 10, speedup: float = 10.0, max_frames: int = 600, dpi: int = 80,
           say=print) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation
    from matplotlib.patches import Circle, Rectangle


    run_dir = Path(run_dir)
    rep_path = run_dir / "report.json"
    if not rep_path.exists() or not (run_dir / "poses.jsonl").exists():
        raise FileNotFoundError(f"{run_dir} has no report.json and poses.jsonl (run `jitfleet scenario` first)")
    rep = json.loads(rep_path.read_text())
    run = json.loads((run_dir / "run.json").read_text())
    out = Path(out) if out else run_dir / "replay.gif"
    mp4 = out.suffix.lower() == ".mp4"
    if mp4 and not (shutil.which("ffmpeg") and animation.FFMpegWriter.isAvailable()):
        raise RuntimeError("MP4 needs ffmpeg, which is not installed on this machine; use --out FILE.gif")
    if out.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"--out must end in .gif or .mp4, got {out.name}")
    tr = tracks(load_poses(run_dir / "poses.jsonl"), run.get("t0", 0.0))
    t_end = float(rep["world_duration_s"])
    step = speedup / fps  # world seconds per frame
    n = int(t_end / step) + 1
    if n > max_frames:
        step = t_end / (max_frames - 1)
        n = max_frames
        say(f"replay: {max_frames} frames at most: {step:.2f} world s per frame")
    times = np.linspace(0.0, t_end, n)
    omap = OccupancyMap.load(rep["map"])
    fig, ax, col = map_axes(omap, rep, tr, (9, 6))
    rids = list(col)
    radius = {r["id"]: r["radius"] for r in rep["robots"]}
    failed_at = {r["id"]: r.get("failed_at") for r in rep["robots"]}
    discs, trails, labels = {}, {}, {}
    for rid in rids:
        discs[rid] = Circle((np.nan, np.nan), radius[rid], color=col[rid], ec="k", zorder=5)
        ax.add_patch(discs[rid])
        trails[rid], = ax.plot([], [], "-", color=col[rid], lw=1.2, alpha=0.7)
        labels[rid] = ax.text(np.nan, np.nan, rid, fontsize=7, zorder=6)
    marks = []
    for t in rep["tasks"]:
        c = OUTCOME_COLOR.get(t["outcome"], "k")
        p, = ax.plot(*t["pickup"], "o", color=c, ms=6, mec="k", mew=0.5, visible=False)
        d, = ax.plot(*t["delivery"], "s", color=c, ms=7, mec="k", mew=0.5, visible=False)
        lab = ax.text(t["delivery"][0], t["delivery"][1], f" {t['id']}@{t['delivery_time']:.0f}s", fontsize=6.5,
                      visible=False)
        marks.append((t["submit_at"], t.get("actual") or (t["delivery_time"] + t["unload_time"]), p, d, lab))
    closures = []
    for e in rep["events"]:
        if e["kind"] == "close_road":
            x0, y0, x1, y1 = e["rect"]
            r = Rectangle((x0, y0), x1 - x0, y1 - y0, color="red", alpha=0.3, hatch="//", visible=False)
            ax.add_patch(r)
            closures.append((e["t"], e.get("until", t_end), r))
    clock = ax.text(0.99, 0.98, "", transform=ax.transAxes, ha="right", va="top", fontsize=11,
                    bbox=dict(fc="white", alpha=0.8))
    ax.set_title(f"{rep['scenario']}: replay at {speedup:g}x world time")

    def frame(i):
        t = times[i]
        for rid in rids:
            v = tr.get(rid)
            if v is None or len(v) == 0:
                continue
            k = int(np.searchsorted(v[:, 0], t, side="right")) - 1
            if k < 0:
                continue
            x, y = v[k, 1], v[k, 2]
            discs[rid].center = (x, y)
            dead = failed_at[rid] is not None and t >= failed_at[rid]
            discs[rid].set_facecolor("black" if dead else col[rid])
            lo = int(np.searchsorted(v[:, 0], t - 15.0))
            trails[rid].set_data(v[lo:k + 1, 1], v[lo:k + 1, 2])
            labels[rid].set_position((x + radius[rid], y + radius[rid]))
            labels[rid].set_text(rid + (" (failed)" if dead else ""))
        for sub, done, p, d, lab in marks:
            vis = sub <= t
            for a in (p, d, lab):
                a.set_visible(vis)
            a_ = 0.35 if t > done else 1.0
            p.set_alpha(a_)
            d.set_alpha(a_)
        for a, b, r in closures:
            r.set_visible(a <= t < b)
        clock.set_text(f"t = {t:6.1f} s")
        return []

    anim = animation.FuncAnimation(fig, frame, frames=n, blit=False)
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = animation.FFMpegWriter(fps=fps) if mp4 else animation.PillowWriter(fps=fps)
    anim.save(str(out), writer=writer, dpi=dpi)
    plt.close(fig)
    say(f"replay: wrote {out} ({n} frames, {fps} fps, {speedup:g}x world time)")
    return out


def parse_args(argv):
    ap = argparse.ArgumentParser(prog="jitfleet replay",
                                 description="Render a recorded run (RUN/poses.jsonl + report.json, from `jitfleet "
                                             "scenario` or `jitfleet demo`) to an animated GIF (matplotlib, pillow "
                                             "writer) or an MP4 (only if ffmpeg is installed).")
    ap.add_argument("run", help="run directory, e.g. runs/demo/paper")
    ap.add_argument("--out", default=None, help="output file .gif or .mp4 (default RUN/replay.gif)")
    ap.add_argument("--fps", type=int, default=10, help="frames per second (default 10)")
    ap.add_argument("--speedup", type=float, default=10.0, help="world seconds per video second (default 10)")
    ap.add_argument("--max-frames", type=int, default=600, help="cap on the number of frames (default 600)")
    ap.add_argument("--dpi", type=int, default=80, help="resolution (default 80)")
    a = ap.parse_args(argv)
    if a.fps < 1 or a.speedup <= 0 or a.max_frames < 2:
        ap.error("--fps >= 1, --speedup > 0, --max-frames >= 2")
    return a


def main(argv=None) -> int:
    a = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        render(a.run, a.out, a.fps, a.speedup, a.max_frames, a.dpi)
    except (FileNotFoundError, RuntimeError, ValueError) as e:
        print(f"jitfleet replay: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
