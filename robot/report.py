"""``robot report``: PNG plots and a one-page HTML summary of a run folder's recordings.

Reads every ``*.mcap`` of the run folder (up to the last complete chunk of a file cut short)
and ``summary.json`` if there is one, and writes into the output folder:

``trajectory.png``  the path from ``/pose`` (simulator ground truth or odometry)
``range.png``       the sonar readings (``/range``) and the fused range ahead (``/range/fused``)
``commands.png``    linear and angular speed commanded (``/command``), safety stops shaded
``timing.png``      per-task histograms of the step durations sampled by ``/timing``
``detections.png``  obstacles per frame and the nearest one ahead (``/detections``)
``report.html``     the summary table, the plots (relative links) and the warnings logged

A plot whose topic is not in the recording is left out and the page says so.
"""

from __future__ import annotations

import html
import json
import math
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib import ticker

from robot.errors import UsageError
from robot.recording import MASK_TOPIC, TOPICS, Recording

DPI = 110
#: topics whose messages the report decodes (the images are only counted)
_TOPICS = ("/pose", "/range", "/range/fused", "/command", "/timing", "/detections", "/safety", "/log")
_LEVELS = {0: "UNKNOWN", 1: "DEBUG", 2: "INFO", 3: "WARNING", 4: "ERROR", 5: "FATAL"}


@dataclass
class RunData:
    """The series a report plots, times in seconds from the first message."""

    t0_ns: int | None = None
    end_s: float = 0.0
    pose: list[tuple[float, float, float]] = field(default_factory=list)
    range_valid: list[tuple[float, float]] = field(default_factory=list)
    range_missing: list[tuple[float, str]] = field(default_factory=list)
    fused: list[tuple[float, float | None]] = field(default_factory=list)
    commands: list[tuple[float, float, float, str]] = field(default_factory=list)
    timing: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    periods_ms: dict[str, float] = field(default_factory=dict)
    detections: list[tuple[float, int, float | None]] = field(default_factory=list)
    stops: list[tuple[float, str]] = field(default_factory=list)
    logs: list[tuple[float, str, str, str]] = field(default_factory=list)
    log_levels: Counter[str] = field(default_factory=Counter)

    def time(self, log_time_ns: int) -> float:
        if self.t0_ns is None:
            self.t0_ns = log_time_ns
        t = (log_time_ns - self.t0_ns) / 1e9
        self.end_s = max(self.end_s, t)
        return t


def collect(recording: Recording) -> RunData:
    data = RunData()
    stopped = False
    for m in recording:
        t = data.time(m.log_time_ns)
        v = m.value
        if not isinstance(v, dict):
            continue
        if m.topic == "/pose":
            if _num(v.get("x")) is not None and _num(v.get("y")) is not None:
                data.pose.append((t, float(v["x"]), float(v["y"])))
        elif m.topic == TOPICS["range"]:
            if v.get("state") == "valid" and _num(v.get("range_m")) is not None:
                data.range_valid.append((t, float(v["range_m"])))
            else:
                data.range_missing.append((t, str(v.get("state"))))
        elif m.topic == TOPICS["fused"]:
            data.fused.append((t, _num(v.get("range_m"))))
        elif m.topic == TOPICS["command"]:
            data.commands.append(
                (t, _num(v.get("linear_m_s")) or 0.0, _num(v.get("angular_rad_s")) or 0.0, str(v.get("source", "")))
            )
        elif m.topic == TOPICS["timing"]:
            for name, stats in (v.get("tasks") or {}).items():
                if isinstance(stats, dict) and _num(stats.get("last_ms")) is not None:
                    data.timing[name].append(float(stats["last_ms"]))
                    if _num(stats.get("period_ms")) is not None:
                        data.periods_ms[name] = float(stats["period_ms"])
        elif m.topic == TOPICS["obstacles"]:
            data.detections.append((t, len(v.get("items") or ()), _num(v.get("ahead_m"))))
        elif m.topic == TOPICS["verdict"]:
            reasons = v.get("reasons") or []
            if reasons and not stopped:
                data.stops.append((t, ", ".join(map(str, reasons))))
            stopped = bool(reasons)
        elif m.topic == TOPICS["log"]:
            level = _LEVELS.get(v.get("level", 0), str(v.get("level")))
            data.log_levels[level] += 1
            if level in ("WARNING", "ERROR", "FATAL") and len(data.logs) < 200:
                data.logs.append((t, level, str(v.get("name", "")), str(v.get("message", ""))))
    return data


def _num(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return None
    return float(value)


# -- plots ------------------------------------------------------------------------------------


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_trajectory(data: RunData, out: Path) -> Path | None:
    if not data.pose:
        return None
    fig, ax = plt.subplots(figsize=(7, 6))
    xs = [p[1] for p in data.pose]
    ys = [p[2] for p in data.pose]
    ax.plot(xs, ys, color="tab:red", lw=1.2, label="robot")
    ax.plot(xs[0], ys[0], marker="o", color="tab:green", ms=8, ls="none", label="start")
    ax.plot(xs[-1], ys[-1], marker="s", color="k", ms=6, ls="none", label="end")
    times = [p[0] for p in data.pose]
    for t, _reason in data.stops:
        i = min(range(len(times)), key=lambda k: abs(times[k] - t))
        ax.plot(xs[i], ys[i], marker="|", color="k", ms=9, ls="none")
    length = sum(math.hypot(x1 - x0, y1 - y0) for x0, y0, x1, y1 in zip(xs, ys, xs[1:], ys[1:], strict=False))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"trajectory: {length:.2f} m, {len(data.stops)} safety stops (|)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=8)
    return _save(fig, out / "trajectory.png")


def plot_range(data: RunData, out: Path) -> Path | None:
    if not data.range_valid and not data.range_missing and not data.fused:
        return None
    fig, ax = plt.subplots(figsize=(9, 4))
    if data.fused:
        ax.plot([f[0] for f in data.fused], [f[1] if f[1] is not None else math.nan for f in data.fused],
                color="tab:green", lw=1.0, label="fused (sonar + camera)")
    if data.range_valid:
        ax.plot([r[0] for r in data.range_valid], [r[1] for r in data.range_valid], ".", ms=2.5, color="tab:blue",
                label="sonar (valid)")
    if data.range_missing:
        ax.plot([r[0] for r in data.range_missing], [4.1] * len(data.range_missing), "|", color="tab:orange", ms=6,
                label="no echo / failed / stale")
    ax.set_ylim(0, 4.3)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("range ahead (m)")
    ax.legend(loc="upper right", fontsize=7)
    return _save(fig, out / "range.png")


def plot_commands(data: RunData, out: Path) -> Path | None:
    if not data.commands:
        return None
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(9, 4.5), sharex=True)
    t = [c[0] for c in data.commands]
    ax.step(t, [c[1] for c in data.commands], where="post", lw=1, color="tab:blue")
    ax.set_ylabel("linear (m/s)")
    ax2.step(t, [c[2] for c in data.commands], where="post", lw=1, color="tab:purple")
    ax2.set_ylabel("angular (rad/s)")
    ax2.set_xlabel("time (s)")
    # shade the spans the safety level held the robot
    spans: list[tuple[float, float]] = []
    start: float | None = None
    for ti, _v, _w, source in data.commands:
        if source == "safety" and start is None:
            start = ti
        elif source != "safety" and start is not None:
            spans.append((start, ti))
            start = None
    if start is not None:
        spans.append((start, max(data.end_s, start)))
    for a, b in spans:
        for axis in (ax, ax2):
            axis.axvspan(a, b, color="tab:red", alpha=0.15, lw=0)
    sources = Counter(c[3] for c in data.commands)
    ax.set_title("commands (red: safety stop); " + ", ".join(f"{k} {n}" for k, n in sources.most_common()), fontsize=9)
    return _save(fig, out / "commands.png")


def plot_timing(data: RunData, out: Path) -> Path | None:
    tasks = [name for name, values in data.timing.items() if values]
    if not tasks:
        return None
    cols = min(3, len(tasks))
    rows = math.ceil(len(tasks) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 2.6 * rows), squeeze=False)
    for ax, name in zip(axes.flat, tasks, strict=False):
        values = np.asarray(data.timing[name])
        period = data.periods_ms.get(name)
        # durations span decades (microseconds to the period): log-spaced bins on a log axis
        lo = max(float(values[values > 0].min()) if (values > 0).any() else 1e-3, 1e-3)
        hi = max(float(values.max()), period or 0.0, lo * 10)
        ax.hist(np.clip(values, lo, None), bins=np.geomspace(lo / 1.2, hi * 1.2, 31), color="tab:blue", alpha=0.8)
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(ticker.NullFormatter())
        if period is not None:
            ax.axvline(period, color="tab:red", ls="--", lw=1)
        ax.set_title(f"{name} (n={len(values)})", fontsize=9)
        ax.set_xlabel("step (ms)" + ("; red: period" if period is not None else ""), fontsize=8)
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    fig.suptitle("task step durations, as sampled by /timing", fontsize=10)
    return _save(fig, out / "timing.png")


def plot_detections(data: RunData, out: Path) -> Path | None:
    if not data.detections:
        return None
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(9, 4.5), sharex=True)
    t = [d[0] for d in data.detections]
    ax.step(t, [d[1] for d in data.detections], where="post", lw=1, color="tab:brown")
    ax.set_ylabel("obstacles")
    ahead = [(d[0], d[2]) for d in data.detections if d[2] is not None]
    if ahead:
        ax2.plot([a[0] for a in ahead], [a[1] for a in ahead], ".", ms=3, color="tab:red")
    ax2.set_ylabel("nearest ahead (m)")
    ax2.set_xlabel("time (s)")
    ax.set_title(f"detections: {sum(d[1] for d in data.detections)} in {len(data.detections)} frames", fontsize=9)
    return _save(fig, out / "detections.png")


PLOTS = (
    ("trajectory", plot_trajectory, "/pose"),
    ("range", plot_range, "/range, /range/fused"),
    ("commands", plot_commands, "/command"),
    ("timing", plot_timing, "/timing"),
    ("detections", plot_detections, "/detections"),
)


# -- the page ---------------------------------------------------------------------------------


def _flatten(prefix: str, value: Any, rows: list[tuple[str, str]], depth: int = 0) -> None:
    if isinstance(value, dict) and depth < 2:
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, rows, depth + 1)
    elif isinstance(value, list) and len(value) > 6:
        rows.append((prefix, f"{len(value)} items"))
    else:
        rows.append((prefix, value if isinstance(value, str) else json.dumps(value)))


def _table(rows: list[tuple[str, str]]) -> str:
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(v))}</td></tr>" for k, v in rows)
    return f"<table>{body}</table>"


@dataclass
class Report:
    out_dir: Path
    html: Path
    plots: list[Path]
    missing: list[str]
    recording: Recording
    data: RunData


def write_report(run_dir: str | Path, out_dir: str | Path | None = None) -> Report:
    """Write the plots and ``report.html`` of ``run_dir`` (a run folder, or one ``.mcap`` file)."""
    run = Path(run_dir)
    recording = Recording(run, topics=_TOPICS)
    out = Path(out_dir) if out_dir is not None else (run / "report" if run.is_dir() else run.parent / f"report-{run.stem}")
    data = collect(recording)
    if not any(r.messages for r in recording.reports):
        raise UsageError(f"{run}: no message could be read ({recording.describe()})")
    summary_path = (run if run.is_dir() else run.parent) / "summary.json"
    summary: dict[str, Any] | None = None
    if summary_path.is_file():
        try:
            summary = json.loads(summary_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise UsageError(f"{summary_path}: cannot read the run summary: {exc}") from None
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"`--out` {out}: cannot create the folder: {exc.strerror or exc}") from None
    plots: list[Path] = []
    missing: list[str] = []
    for name, plot, topics in PLOTS:
        path = plot(data, out)
        if path is None:
            missing.append(f"{name} (no {topics} in the recording)")
        else:
            plots.append(path)

    counts = recording.topic_counts
    rows: list[tuple[str, str]] = [
        ("recording", str(run)),
        ("files", ", ".join(f.name for f in recording.files)),
        ("read", recording.describe()),
        ("duration", f"{data.end_s:.1f} s"),
        ("camera frames", str(counts.get(TOPICS["frame"], 0))),
        ("detection masks", str(counts.get(MASK_TOPIC, 0))),
        ("safety stops", str(len(data.stops))),
        ("log lines", ", ".join(f"{k} {n}" for k, n in data.log_levels.most_common()) or "none"),
    ]
    meta = recording.metadata
    if meta:
        rows.append(("recorded with", ", ".join(f"{k}={v}" for k, v in sorted(meta.items()) if k != "time_offset_s")))
    topic_rows = [(topic, str(n)) for topic, n in sorted(counts.items())]
    summary_rows: list[tuple[str, str]] = []
    if summary is not None:
        _flatten("", summary, summary_rows)

    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>run report: {html.escape(run.name)}</title>",
        "<style>body{font-family:sans-serif;max-width:1000px;margin:1em auto;color:#222}"
        "table{border-collapse:collapse;margin:0.5em 0 1em}th,td{border:1px solid #ccc;padding:2px 8px;"
        "text-align:left;font-size:13px;vertical-align:top}th{background:#f4f4f4;font-weight:normal}"
        "img{max-width:100%;display:block;margin:0.5em 0 1.5em}.warn{color:#a40}</style></head><body>",
        f"<h1>Run report: {html.escape(run.name)}</h1>",
        "<h2>Summary</h2>",
        _table(rows),
    ]
    if recording.truncated:
        parts.append(f"<p class='warn'>Cut short: {html.escape(recording.describe())}</p>")
    if summary_rows:
        parts += ["<h2>summary.json</h2>", _table(summary_rows)]
    parts += ["<h2>Plots</h2>"]
    for p in plots:
        parts.append(f"<img src='{html.escape(p.name)}' alt='{html.escape(p.stem)}'>")
    if missing:
        parts.append("<p>Not plotted: " + html.escape("; ".join(missing)) + ".</p>")
    parts += ["<h2>Messages per topic</h2>", _table(topic_rows)]
    if data.logs:
        parts.append("<h2>Warnings and errors logged</h2>")
        parts.append(_table([(f"{t:.2f} s {level}", f"{name}: {msg}") for t, level, name, msg in data.logs]))
    parts.append("</body></html>")
    page = out / "report.html"
    page.write_text("\n".join(parts))
    return Report(out, page, plots, missing, recording, data)
