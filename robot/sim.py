"""``robot sim``: the firmware driving the simulated robot on a virtual clock.

The firmware is the same object that runs on the robot (:class:`robot.app.Firmware`); only
its drivers are the simulated twins of :mod:`drivers.sim.fakes`, sharing one MuJoCo world.
Ground truth is sampled by the simulator itself (never charged to the robot's time) and
goes into the run summary.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import math
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

from robot.app import Firmware
from robot.clock import new_virtual_loop
from robot.config import Config, load_config, sim_config
from robot.errors import UsageError
from robot.loop import ChargeMode, DeviceSpeed, Runtime, parse_device_speed
from robot.record import MemoryRecorder

#: faults that can be scheduled with ``--fault NAME@START[:END]``
FAULTS: tuple[str, ...] = (
    "camera_black",
    "camera_stalled",
    "motor_disconnect",
    "sonar_dead",
    "sonar_no_echo",
    "sonar_stall",
)
#: tasks that can be slowed with ``--fault slow:TASK[*FACTOR]@START[:END]`` (every charge of
#: the task multiplied by FACTOR, default 20) or killed with ``--fault kill:TASK@START``
TASK_FAULTS = ("kill", "slow")


@dataclass(frozen=True)
class FaultWindow:
    name: str
    start_s: float
    end_s: float | None = None

    @classmethod
    def parse(cls, text: str) -> FaultWindow:
        """``NAME@START`` or ``NAME@START:END`` (seconds of sim time)."""
        name, at, window = text.partition("@")
        kind, _, task = name.partition(":")
        allowed = ", ".join(FAULTS + tuple(f"{k}:TASK" for k in TASK_FAULTS))
        if not at or (name not in FAULTS and not (kind in TASK_FAULTS and task)):
            raise UsageError(f"`--fault` must be NAME@START[:END] with NAME one of {allowed}; got {text!r}")
        if kind == "slow" and "*" in task:
            task_name, _, factor = task.partition("*")
            try:
                ok = bool(task_name) and 1.0 <= float(factor) <= 1000.0
            except ValueError:
                ok = False
            if not ok:
                raise UsageError(f"`--fault slow:TASK*FACTOR` needs FACTOR in [1, 1000]; got {text!r}")
        start, _, end = window.partition(":")
        try:
            start_s = float(start)
            end_s = float(end) if end else None
        except ValueError:
            raise UsageError(f"`--fault` times must be seconds, as in camera_black@10:12; got {text!r}") from None
        if start_s < 0 or (end_s is not None and end_s <= start_s):
            raise UsageError(f"`--fault` needs 0 <= START < END; got {text!r}")
        return cls(name, start_s, end_s)


@dataclass
class SimOptions:
    world: str = "office"
    duration_s: float = 60.0
    seed: int = 0
    out: Path | None = None
    device_speed: str = "1"
    realtime: bool = False
    charge: ChargeMode = "model"
    #: config files layered over the defaults, in order
    config: list[Path] | None = None
    faults: list[FaultWindow] = field(default_factory=list)
    progress: bool = True
    plots: bool = True


@dataclass
class SimRun:
    """Everything a finished run leaves behind (for the summary, plots and tests)."""

    options: SimOptions
    config: Config
    device: DeviceSpeed
    firmware: Firmware
    recorder: MemoryRecorder
    world: Any
    spec: Any
    motor_trace: list[Any]
    truth: list[tuple[float, float, float, float, float, float]]
    clearance: list[tuple[float, float]]
    started_s: float
    ended_s: float
    wall_s: float
    stop_reason: str
    camera_frames: int


def default_out_dir(world: str) -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path("runs") / f"{stamp}-{Path(world).stem}"


def body_from_config(cfg: Config) -> Any:
    """The simulated robot body with the geometry the firmware's config states."""
    from drivers.sim.body import RobotBody

    r = cfg.robot
    return RobotBody(
        wheel_base_m=r.wheel_base_m,
        max_wheel_speed_m_s=r.max_wheel_speed_m_s,
        camera_height_m=r.camera_height_m,
        camera_pitch_deg=r.camera_pitch_deg,
        camera_x_m=r.camera_x_m,
        camera_width_px=r.camera_width_px,
        camera_height_px=r.camera_height_px,
        camera_hfov_deg=r.camera_hfov_deg,
        camera_vfov_deg=r.camera_vfov_deg,
        camera_fps=cfg.loop.camera_hz,
        sonar_x_m=r.sonar_x_m,
    )


class _Progress:
    """One status line on stderr, redrawn at most every 0.25 s of wall time."""

    def __init__(self, stream: TextIO, duration_s: float, enabled: bool) -> None:
        self.stream = stream
        self.duration_s = duration_s
        self.enabled = enabled
        self.tty = enabled and stream.isatty()
        self._last_wall = 0.0
        self._last_line_t = -math.inf
        self._wall0 = time.perf_counter()

    def update(self, t: float, distance_m: float, state: str, force: bool = False) -> None:
        if not self.enabled:
            return
        wall = time.perf_counter()
        speed = t / max(wall - self._wall0, 1e-9)
        width = 24
        done = int(width * min(1.0, t / self.duration_s)) if self.duration_s > 0 else width
        line = (
            f"[{'#' * done}{'.' * (width - done)}] sim {t:6.1f}/{self.duration_s:.0f} s  "
            f"{distance_m:6.2f} m  {state:<24.24s} x{speed:4.1f} real time"
        )
        if self.tty:
            if force or wall - self._last_wall >= 0.25:
                self.stream.write("\r" + line)
                self.stream.flush()
                self._last_wall = wall
        elif force or wall - self._last_wall >= 1.0 or t - self._last_line_t >= 10.0:
            self.stream.write(line + "\n")
            self.stream.flush()
            self._last_line_t = t
            self._last_wall = wall

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _state_text(fw: Firmware) -> str:
    command = fw.board.command
    if command is None:
        return "starting"
    if command.is_stop:
        return f"stop ({command.reason})"
    return f"{command.reason} {command.linear_m_s:.2f} m/s"


def run_sim(
    options: SimOptions,
    *,
    stream: TextIO = sys.stderr,
    on_loop_ready: Callable[[asyncio.AbstractEventLoop, Firmware, Any], None] | None = None,
    on_frame: Callable[[Any, Any], None] | None = None,
) -> SimRun:
    """Build the world and the firmware, drive for ``options.duration_s`` of sim time.

    ``on_loop_ready(loop, firmware, faults)`` runs once the loop exists (to schedule scenario
    events); ``on_frame(frame, world)`` sees every camera frame with the world at its frame
    time (ground truth for evaluations)."""
    from drivers.sim.engine import SimWorld
    from drivers.sim.fakes import SimCamera, SimFaults, SimMotors, SimSonar
    from drivers.sim.world import WorldError, load_world

    if not (isinstance(options.duration_s, int | float) and 0 < options.duration_s <= 24 * 3600):
        raise UsageError(f"`--duration` must be in (0, 86400] seconds; got {options.duration_s!r}")
    device = parse_device_speed(options.device_speed)
    try:
        spec = load_world(options.world)
    except WorldError as exc:
        raise UsageError(str(exc)) from None
    cfg = sim_config(load_config(options.config))
    body = body_from_config(cfg)
    loop = new_virtual_loop(realtime=options.realtime)
    # development runs (--debug) use asyncio's debug mode: it logs any step over 100 ms
    loop.set_debug(logging.getLogger().isEnabledFor(logging.DEBUG))
    recorder = MemoryRecorder()
    truth: list[tuple[float, float, float, float, float, float]] = []
    clearance: list[tuple[float, float]] = []
    progress = _Progress(stream, options.duration_s, options.progress)
    seed = int(options.seed)
    try:
        asyncio.set_event_loop(loop)
        with SimWorld(spec, body, seed=seed) as world:
            faults = SimFaults()
            camera = SimCamera(world, faults, seed=seed * 4 + 1, on_frame=on_frame)
            sonar = SimSonar(world, faults, seed=seed * 4 + 2)
            motors = SimMotors(world, faults)
            runtime = Runtime(workers=cfg.loop.workers, device=device, charge=options.charge, seed=seed)
            floor_map = None
            if cfg.localize.enabled and not cfg.localize.map:
                # the localization's map is the simulated world, unless the config names another
                from robot.perception.localize import FloorMap

                floor_map = FloorMap.from_world(spec, static_obstacles=cfg.localize.static_obstacles)
            fw = Firmware(cfg, camera=camera, sonar=sonar, motors=motors, runtime=runtime, recorder=recorder,
                          floor_map=floor_map)
            stop_distance = cfg.safety.stop_distance_m

            def sample_truth() -> None:
                now = loop.time()
                world.advance_to(now)
                x, y, yaw = world.pose()
                truth.append((now, x, y, yaw, world.path_error_m(), world.range_ahead_m(stop_distance * 4)))
                if len(truth) % 5 == 1:
                    clearance.append((now, world.clearance_m()))
                loop.call_at(now + 0.01, sample_truth)

            def show_progress() -> None:
                now = loop.time()
                progress.update(now, world.distance_m, _state_text(fw))
                loop.call_at(now + 0.1, show_progress)

            def schedule_faults() -> None:
                for window in options.faults:
                    loop.call_at(window.start_s, _set_fault, fw, faults, window.name, True)
                    if window.end_s is not None:
                        loop.call_at(window.end_s, _set_fault, fw, faults, window.name, False)

            def on_signal(name: str) -> None:
                fw.loop.request_stop(name)

            for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
                loop.add_signal_handler(sig, on_signal, sig.name)
            loop.call_soon(sample_truth)
            loop.call_soon(show_progress)
            loop.call_soon(schedule_faults)
            if on_loop_ready is not None:
                on_loop_ready(loop, fw, faults)
            wall0 = time.perf_counter()
            started = loop.time()
            try:
                stop_reason = loop.run_until_complete(fw.run(options.duration_s))
            finally:
                motors.close()
                camera.close()
                sonar.close()
            wall_s = time.perf_counter() - wall0
            ended = loop.time()
            world.advance_to(ended)
            progress.update(ended, world.distance_m, stop_reason, force=True)
            progress.close()
            return SimRun(
                options=options,
                config=cfg,
                device=device,
                firmware=fw,
                recorder=recorder,
                world=world,
                spec=spec,
                motor_trace=list(motors.trace),
                truth=truth,
                clearance=clearance,
                started_s=started,
                ended_s=ended,
                wall_s=wall_s,
                stop_reason=stop_reason,
                camera_frames=getattr(camera, "frames_delivered", 0),
            )
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
            loop.remove_signal_handler(sig)
        asyncio.set_event_loop(None)
        loop.close()


def _set_fault(fw: Firmware, faults: Any, name: str, on: bool) -> None:
    kind, _, task = name.partition(":")
    if kind == "slow":
        task, _, factor = task.partition("*")
        if on:
            fw.runtime.slowdown[task] = float(factor) if factor else 20.0
        else:
            fw.runtime.slowdown.pop(task, None)
    elif kind == "kill":
        if on and task in fw.loop.tasks:
            fw.loop.tasks[task].kill()
    else:
        setattr(faults, name, on)


def write_run(run: SimRun, out: Path, *, plots: bool = True) -> dict[str, Any]:
    """Write ``summary.json``, the motor trace and the plots into ``out``; return the summary."""
    from robot.summary import summarize

    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(run)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    with (out / "motors.csv").open("w") as f:
        f.write("t_s,left,right\n")
        for cmd in run.motor_trace:
            f.write(f"{cmd.t:.6f},{cmd.left:.6f},{cmd.right:.6f}\n")
    if plots:
        from robot.plots import write_plots

        write_plots(run, out)
    return summary


def options_dict(options: SimOptions) -> dict[str, Any]:
    d = dataclasses.asdict(options)
    d["out"] = str(options.out) if options.out else None
    d["config"] = [str(p) for p in options.config] if options.config else None
    d["faults"] = [f"{w.name}@{w.start_s:g}" + (f":{w.end_s:g}" if w.end_s is not None else "") for w in options.faults]
    return d
