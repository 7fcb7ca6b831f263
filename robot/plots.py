"""PNG plots of a simulated run: trajectory over the map, range over time, task timings."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib import patches


def _draw_map(ax: Any, spec: Any) -> None:
    for room in spec.rooms:
        x0, y0, x1, y1 = room.footprint
        ax.add_patch(patches.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=True, lw=0, fc="0.96"))
        ax.text((x0 + x1) / 2, y1 - 0.15, room.name, ha="center", va="top", fontsize=8, color="0.3")
    for wall in spec.walls:
        cx, cy, hx, hy = wall.rect
        ax.add_patch(patches.Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color="0.25", lw=0))
    xs = [p[0] for p in spec.path.points]
    ys = [p[1] for p in spec.path.points]
    ax.plot(xs, ys, color="tab:blue", lw=4, alpha=0.3, label="tape")
    for ob in spec.obstacles:
        moving = bool(getattr(ob, "waypoints", None))
        colour = "tab:purple" if moving else "tab:brown"
        if ob.shape == "cylinder":
            ax.add_patch(patches.Circle(ob.at, ob.radius_m, color=colour, alpha=0.6))
        else:
            sx, sy = ob.size_m[0], ob.size_m[1]
            yaw = math.radians(getattr(ob, "yaw_deg", 0.0))
            # rectangle anchored at its corner, rotated about the centre
            cx, cy = ob.at
            corner = (
                cx - (sx / 2) * math.cos(yaw) + (sy / 2) * math.sin(yaw),
                cy - (sx / 2) * math.sin(yaw) - (sy / 2) * math.cos(yaw),
            )
            ax.add_patch(patches.Rectangle(corner, sx, sy, angle=math.degrees(yaw), color=colour, alpha=0.6))
        if moving:
            wx = [p[0] for p in ob.waypoints]
            wy = [p[1] for p in ob.waypoints]
            ax.plot(wx, wy, ls=":", color=colour)
    ax.plot(*spec.start.at, marker="o", color="tab:green", ms=8, ls="none", label="start")
    ax.add_patch(patches.Circle(spec.goal.at, spec.goal.radius_m, fill=False, ec="tab:green", ls="--"))


def write_plots(run: Any, out: Path) -> list[Path]:
    paths = []
    spec = run.spec
    # trajectory
    fig, ax = plt.subplots(figsize=(8, 6))
    _draw_map(ax, spec)
    if run.truth:
        ax.plot([s[1] for s in run.truth], [s[2] for s in run.truth], color="tab:red", lw=1.2, label="robot")
    for c in run.world.collisions:
        ax.plot(c.x, c.y, marker="x", color="red", ms=12, mew=3, ls="none")
    for t, reason in run.firmware.stop_events:
        if reason.startswith("safety:"):
            sample = min(run.truth, key=lambda s: abs(s[0] - t)) if run.truth else None
            if sample:
                ax.plot(sample[1], sample[2], marker="|", color="k", ms=8, ls="none")
    ax.set_aspect("equal")
    ax.set_title(f"{spec.name}: {run.world.distance_m:.1f} m, {len(run.world.collisions)} collisions")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    paths.append(out / "trajectory.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # range over time
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True, height_ratios=[2, 1])
    ranges = run.recorder.get("range")
    valid = [(t, r.range_m) for t, r in ranges if r.range_m is not None]
    missing = [t for t, r in ranges if r.range_m is None]
    if run.truth:
        ax.plot([s[0] for s in run.truth], [s[5] if s[5] is not None else float("nan") for s in run.truth],
                color="0.6", lw=1, label="true range ahead")
    if valid:
        ax.plot([v[0] for v in valid], [v[1] for v in valid], ".", ms=2.5, color="tab:blue", label="sonar (valid)")
    if missing:
        ax.plot(missing, [4.1] * len(missing), "|", color="tab:orange", ms=6, label="no echo / failed")
    ax.axhline(run.config.safety.stop_distance_m, color="tab:red", ls="--", lw=1, label="stop distance")
    ax.set_ylim(0, 4.3)
    ax.set_ylabel("range (m)")
    ax.legend(loc="upper right", fontsize=7)
    commands = run.recorder.get("command")
    ax2.plot([t for t, _ in commands], [c.linear_m_s for _, c in commands], lw=1, label="v (m/s)")
    ax2.plot([t for t, _ in commands], [c.angular_rad_s / 10 for _, c in commands], lw=1, label="w/10 (rad/s)")
    ax2.set_xlabel("sim time (s)")
    ax2.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    paths.append(out / "range.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # task timings
    tasks = run.firmware.loop.tasks
    fig, ax = plt.subplots(figsize=(8, 4))
    data = [tasks[n].stats.durations.values() * 1e3 for n in tasks]
    ax.boxplot(data, tick_labels=list(tasks), whis=(1, 99), showfliers=False)
    for i, name in enumerate(tasks, start=1):
        ax.plot(i, tasks[name].period_s * 1e3, marker="_", ms=30, color="tab:red")
    ax.set_yscale("log")
    ax.set_ylabel("step duration (ms, loop clock); red: period")
    ax.set_title(f"task timings (device speed {run.device.name})")
    fig.tight_layout()
    paths.append(out / "timings.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
