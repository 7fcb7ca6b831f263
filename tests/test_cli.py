"""`robot` on bad input: exit status 2, one line naming what is wrong, no traceback."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from robot.cli import main


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "robot", *args], capture_output=True, text=True, timeout=120)


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("robot: error: ") and "\n" not in err and "Traceback" not in err, err
    return err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["sim", "--world", "ofice"], "ofice.*did you mean 'office'"),
        (["sim", "--duration", "-5"], "`--duration` must be in"),
        (["sim", "--device-speed", "pi5"], "`--device-speed` must be one of 1, pi4"),
        (["sim", "--fault", "camera_blak@3"], "`--fault` must be NAME@START"),
        (["sim", "--fault", "camera_black@5:2"], "START < END"),
        (["sim", "--fault", "slow:path*0@1"], "FACTOR in"),
        (["sim", "--charge", "guess"], "invalid choice: 'guess'"),
        (["sim", "--bogus"], "unrecognized arguments: --bogus"),
        (["teleport"], "invalid choice: 'teleport'"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(capsys, args, message):
    assert main(args) == 2
    import re

    assert re.search(message, one_line_error(capsys))


def test_bad_world_and_config_files_name_the_file_and_key(capsys, tmp_path):
    world = tmp_path / "w.toml"
    world.write_text('name = "w"\n[[rooms]]\nname = "A"\nfootprint = [0, 0, 3, 3]\nwal_texture = "brick"\n')
    assert main(["sim", "--world", str(world)]) == 2
    err = one_line_error(capsys)
    assert str(world) in err and "wal_texture" in err and "wall_texture" in err
    config = tmp_path / "c.toml"
    config.write_text("[control]\ncruise_m_s = 9\n")
    assert main(["sim", "--world", "office", "--config", str(config), "--duration", "1"]) == 2
    err = one_line_error(capsys)
    assert str(config) in err and "control.cruise_m_s" in err and "got 9" in err


def test_path_outside_every_room_and_overlapping_obstacles_are_rejected(capsys, tmp_path):
    base = (
        'name = "w"\n[[rooms]]\nname = "A"\nfootprint = [0, 0, 3, 3]\n'
        "[start]\nat = [0.5, 1.5]\n[goal]\nname = \"g\"\nat = [2.5, 1.5]\nradius_m = 0.3\n"
    )
    outside = tmp_path / "outside.toml"
    outside.write_text(base + "[path]\npoints = [[0.5, 1.5], [5.0, 1.5]]\n")
    assert main(["sim", "--world", str(outside)]) == 2
    assert "path" in one_line_error(capsys)
    overlap = tmp_path / "overlap.toml"
    box = '[[obstacles]]\nname = "{n}"\nclass = "box"\nshape = "box"\nsize_m = [0.4, 0.4, 0.4]\nat = [1.5, 2.5]\n'
    overlap.write_text(base + "[path]\npoints = [[0.5, 1.5], [2.5, 1.5]]\n" + box.format(n="a") + box.format(n="b"))
    assert main(["sim", "--world", str(overlap)]) == 2
    assert "overlap" in one_line_error(capsys)


def test_debug_shows_the_traceback():
    result = run_cli("--debug", "sim", "--world", "ofice")
    assert result.returncode != 0
    assert "Traceback" in result.stderr


def test_json_summary_on_stdout(tmp_path):
    result = run_cli("sim", "--world", "corridor", "--duration", "3", "--seed", "1", "--out", str(tmp_path / "r"),
                     "--json", "--no-plots", "--no-progress")
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads(result.stdout)
    on_disk = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary == on_disk
    for key in ("world", "seed", "duration_s", "wall_s", "device_speed", "distance_m", "collisions",
                "min_clearance_m", "goal_reached", "path_error_m", "loop", "latency_ms", "safety"):
        assert key in summary
    assert set(summary["loop"]) >= {"overruns", "jitter_ms_p99", "tasks"}
    assert set(summary["loop"]["tasks"]["control"]) >= {"period_ms", "p50_ms", "p99_ms", "overruns"}
    assert set(summary["latency_ms"]) >= {"frame_to_command_p99", "obstacle_to_stop_max"}
    assert set(summary["safety"]) >= {"stops", "reasons"}
    assert summary["duration_s"] == pytest.approx(3.0)


def test_a_run_folder_has_the_summary_the_trace_and_the_plots(tmp_path):
    out = tmp_path / "run"
    result = run_cli("sim", "--world", "clutter", "--duration", "4", "--out", str(out), "--no-progress")
    assert result.returncode == 0, result.stderr[-2000:]
    assert "collisions" in result.stdout and f"run folder: {out}" in result.stdout
    for name in ("trajectory.png", "range.png", "timings.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    rows = (out / "motors.csv").read_text().splitlines()
    assert rows[0] == "t_s,left,right" and len(rows) > 50
