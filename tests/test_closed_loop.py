"""The whole firmware on the simulated robot, on virtual time: each safety rule is checked on
the fake motors' trace (every wheel command the firmware sent, with its loop time)."""

from __future__ import annotations

import bisect
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from robot.sim import SimOptions, SimRun, run_sim, write_run

SONAR_PERIOD_S = 1 / 16
CONTROL_PERIOD_S = 1 / 20


def drive(world: Path, duration_s: float, events=(), **options) -> SimRun:
    """Run the firmware for ``duration_s`` of sim time; ``events`` are (t, fn(loop, fw, faults, world))."""

    def ready(loop, fw, faults):
        world_ = fw.motors.world
        for t, fn in events:
            loop.call_at(t, fn, loop, fw, faults, world_)

    opts = SimOptions(world=str(world), duration_s=duration_s, seed=3, progress=False, plots=False, **options)
    return run_sim(opts, stream=io.StringIO(), on_loop_ready=ready)


def wheels_at(run: SimRun, t: float) -> tuple[float, float]:
    times = [c.t for c in run.motor_trace]
    i = bisect.bisect_right(times, t) - 1
    return (run.motor_trace[i].left, run.motor_trace[i].right) if i >= 0 else (0.0, 0.0)


def first_stop_after(run: SimRun, t: float) -> float | None:
    for c in run.motor_trace:
        if c.t >= t and c.left == 0.0 and c.right == 0.0:
            return c.t
    return None


def first_move_after(run: SimRun, t: float) -> float | None:
    for c in run.motor_trace:
        if c.t >= t and (c.left != 0.0 or c.right != 0.0):
            return c.t
    return None


def stop_reason_after(run: SimRun, t: float) -> str:
    for at, reason in run.firmware.stop_events:
        if at >= t:
            return reason
    raise AssertionError(f"no stop after {t}: {run.firmware.stop_events}")


def test_the_robot_follows_the_tape_when_nothing_is_wrong(room):
    run = drive(room, 8.0)
    assert run.world.distance_m > 1.2
    assert max(err for *_, err, _r in run.truth) < 0.05
    assert wheels_at(run, 7.9) != (0.0, 0.0)
    assert run.world.collisions == []


def test_the_unet_runs_once_a_frame_for_both_the_detect_and_the_path_task(room, monkeypatch):
    """With ``[detect] appearance = "segment"`` (the default) the detect task takes the U-Net's
    obstacle class on every frame and the path task shares that frame's run: the bench costs the
    U-Net on every frame, and never twice on one."""
    from collections import Counter

    from robot.perception.segment import Segmenter

    runs: Counter[float] = Counter()
    segment = Segmenter.segment

    def counted(self, frame):
        runs[frame.t] += 1
        return segment(self, frame)

    monkeypatch.setattr(Segmenter, "segment", counted)
    run = drive(room, 3.0)
    path_frames = {t for t, _ in run.recorder.get("path")}
    detect_frames = {t for t, _ in run.recorder.get("obstacles")}
    assert max(runs.values()) == 1  # never twice for one frame
    assert path_frames and path_frames <= set(runs)  # the path task used the shared run
    assert detect_frames <= set(runs) and len(detect_frames) >= 1.8 * len(path_frames)  # 30 Hz against 15


def test_obstacle_placed_in_front_gives_a_stop_within_two_sonar_periods(room):
    placed_at = 4.0

    def place(loop, fw, faults, world):
        x, y, _yaw = world.pose()
        # the crate's near face 0.2 m ahead of the sonar (stop distance 0.25 m)
        world.pin_obstacle("crate", x + 0.09 + 0.20 + 0.15, y)

    run = drive(room, 6.0, [(placed_at, place)])
    assert wheels_at(run, placed_at - 0.01) != (0.0, 0.0)  # driving when it appeared
    stop = first_stop_after(run, placed_at)
    assert stop is not None and stop - placed_at <= 2 * SONAR_PERIOD_S
    assert stop_reason_after(run, placed_at) == "safety:obstacle"
    assert first_move_after(run, stop) is None  # the crate stays: the robot stays stopped
    assert run.world.collisions == []


def test_obstacle_removed_lets_the_robot_resume_on_fresh_readings(room):
    def place(loop, fw, faults, world):
        x, y, _yaw = world.pose()
        world.pin_obstacle("crate", x + 0.09 + 0.20 + 0.15, y)

    def remove(loop, fw, faults, world):
        world.pin_obstacle("crate", 2.0, 2.6)

    run = drive(room, 9.0, [(3.0, place), (5.0, remove)])
    stop = first_stop_after(run, 3.0)
    assert stop is not None and stop < 5.0
    assert first_move_after(run, stop) > 5.0  # nothing moves while the crate is there
    resumed = first_move_after(run, 5.0)
    # fresh echoes clear the sonar at once; the camera's background still holds the crate
    # (a "ghost") until it is absorbed (absorb_frames still frames), then its stop holds
    # camera_hold_s longer
    detect, safety = run.config.detect, run.config.safety
    bound = detect.absorb_frames / run.config.loop.camera_hz + safety.camera_hold_s + 0.5
    assert resumed is not None and resumed - 5.0 <= bound


def _set(name, value):
    def fn(loop, fw, faults, world):
        setattr(faults, name, value)

    return fn


def test_no_echo_stops_the_robot_and_fresh_echoes_resume_it(room):
    run = drive(room, 8.0, [(3.0, _set("sonar_no_echo", True)), (5.0, _set("sonar_no_echo", False))])
    stop = first_stop_after(run, 3.0)
    hold = run.config.safety.echo_hold_s
    # a valid echo vouches for the space ahead for at most echo_hold_s, then no echo stops it
    assert stop is not None and stop - 3.0 <= hold + CONTROL_PERIOD_S + SONAR_PERIOD_S
    assert stop_reason_after(run, 3.0) in ("safety:no_echo", "safety:obstacle")
    assert first_move_after(run, stop) >= 5.0
    assert wheels_at(run, 6.0) != (0.0, 0.0)


def test_dead_sonar_stops_the_robot_at_once(room):
    run = drive(room, 5.0, [(3.0, _set("sonar_dead", True))])
    stop = first_stop_after(run, 3.0)
    assert stop is not None and stop - 3.0 <= 2 * SONAR_PERIOD_S
    assert stop_reason_after(run, 3.0) == "safety:sonar_failed"


def test_stale_range_from_a_hung_sonar_call_stops_the_robot(room):
    run = drive(room, 6.0, [(3.0, _set("sonar_stall", True)), (4.5, _set("sonar_stall", False))])
    stop = first_stop_after(run, 3.0)
    stale_s = run.config.safety.range_stale_periods * SONAR_PERIOD_S
    assert stop is not None and stop - 3.0 <= stale_s + SONAR_PERIOD_S + CONTROL_PERIOD_S
    assert stop_reason_after(run, 3.0) == "safety:range_stale"
    assert first_move_after(run, stop) > 4.5
    assert wheels_at(run, 5.9) != (0.0, 0.0)


def test_stale_frame_stops_the_robot(room):
    run = drive(room, 6.0, [(3.0, _set("camera_stalled", True)), (4.0, _set("camera_stalled", False))])
    stop = first_stop_after(run, 3.0)
    stale_s = run.config.safety.frame_stale_periods / run.config.loop.camera_hz
    assert stop is not None and stop - 3.0 <= stale_s + 2 * CONTROL_PERIOD_S
    assert stop_reason_after(run, 3.0) == "safety:frame_stale"
    assert first_move_after(run, stop) > 4.0
    assert wheels_at(run, 5.9) != (0.0, 0.0)


def test_black_frames_stop_the_robot(room):
    run = drive(room, 5.0, [(3.0, _set("camera_black", True))])
    stop = first_stop_after(run, 3.0)
    assert stop is not None and stop - 3.0 <= 1 / 15 + 1 / 30 + 2 * CONTROL_PERIOD_S
    assert stop_reason_after(run, 3.0) == "safety:frame_invalid"


@pytest.mark.parametrize("task", ["path", "camera", "sonar"])
def test_a_killed_task_stops_the_robot_for_good(room, task):
    def kill(loop, fw, faults, world):
        fw.loop.tasks[task].kill()

    run = drive(room, 5.0, [(3.0, kill)])
    stop = first_stop_after(run, 3.0)
    assert stop is not None and stop - 3.0 <= CONTROL_PERIOD_S + 1e-9
    assert stop_reason_after(run, 3.0) == f"safety:task_dead:{task}"
    assert first_move_after(run, stop) is None
    assert run.firmware.loop.tasks[task].state == "dead"


def test_lost_motor_link_stops_the_robot(room):
    run = drive(room, 5.0, [(3.0, _set("motor_disconnect", True))])
    assert stop_reason_after(run, 3.0) == "safety:motor_link"
    # the controller stops the wheels by itself after its heartbeat timeout
    x0 = [s for s in run.truth if s[0] >= 3.5][0][1]
    x1 = run.truth[-1][1]
    assert abs(x1 - x0) < 0.01


def test_every_run_ends_with_the_motors_commanded_to_zero(room):
    run = drive(room, 2.0)
    last = run.motor_trace[-1]
    assert (last.left, last.right) == (0.0, 0.0)
    assert run.stop_reason == "duration"


def test_runs_reproduce_from_their_seed(room, tmp_path):
    a = write_run(drive(room, 4.0), tmp_path / "a", plots=False)
    b = write_run(drive(room, 4.0), tmp_path / "b", plots=False)
    for summary in (a, b):
        for key in ("wall_s", "realtime_factor", "options"):
            summary.pop(key)
    assert a == b
    assert (tmp_path / "a" / "motors.csv").read_text() == (tmp_path / "b" / "motors.csv").read_text()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_sigterm_to_a_running_robot_sim_leaves_the_motors_at_zero(room, tmp_path, sig):
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "robot", "sim", "--world", str(room), "--duration", "3600", "--realtime",
         "--out", str(out), "--no-plots"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True,
    )
    try:
        # wait until it is driving (the progress line shows a speed)
        deadline = time.monotonic() + 60
        seen = ""
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            seen += line
            if "follow" in line and "m/s" in line:
                break
        else:
            raise AssertionError(f"robot sim did not start driving: {seen[-2000:]}")
        time.sleep(0.5)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + sig, stderr[-2000:]
    rows = (out / "motors.csv").read_text().splitlines()[1:]
    moving = [r for r in rows if r.split(",")[1:] != ["0.000000", "0.000000"]]
    assert moving, "the robot never drove"
    assert rows[-1].split(",")[1:] == ["0.000000", "0.000000"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stop_reason"] == sig.name
