"""``robot replay``: the perception offline on a recording (whole or cut short) or a video."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

import robot.commands
from robot.cli import main
from robot.config import Config
from robot.errors import UsageError
from robot.recording import McapRecorder, Recording
from robot.replay import replay
from robot.state import Command
from tests.test_recording import chunk_messages, frame

OFFSET = 1.7e9


def floor_scene(k: int, rng: np.random.Generator, *, block_from: int | None = None) -> np.ndarray:
    """A textured floor with sensor noise; from frame ``block_from`` a box stands ahead."""
    base = cv2.GaussianBlur(np.random.default_rng(0).uniform(60, 160, (240, 320)).astype(np.float32), (0, 0), 2.0)
    gray = np.clip(base + rng.normal(0, 2.0, base.shape), 0, 255).astype(np.uint8)
    if block_from is not None and k >= block_from:
        gray[150:200, 135:185] = 235
    return cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)


def write_drive(path, frames: int, *, block_from: int | None = None, speed: float = 0.0, chunk_size: int = 512 * 1024):
    rng = np.random.default_rng(1)
    with McapRecorder(path, frame_every=1, chunk_size=chunk_size, blocking=True, time_offset_s=OFFSET) as rec:
        for k in range(frames):
            t = 100.0 + k / 15
            rec.write("command", t - 0.01, Command(t - 0.01, speed, 0.0, "path", "follow"))
            rec.write("frame", t, frame(t, k, floor_scene(k, rng, block_from=block_from)))
    return rec.files


def cli(monkeypatch, *args: str) -> int:
    monkeypatch.setattr(robot.commands, "MODULES", ("replay", "report"))
    return main(list(args))


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("robot: error: ") and "\n" not in err and "Traceback" not in err, err
    return err


def test_replay_of_a_recording_finds_the_obstacle_and_records_its_outputs(tmp_path):
    write_drive(tmp_path / "run", 50, block_from=38)
    result = replay(tmp_path / "run", tmp_path / "out", Config())
    assert result.kind == "mcap" and result.frames == 50 and result.recovery is None and result.resized_from is None
    assert result.frame_times == pytest.approx([100.0 + k / 15 for k in range(50)], abs=1e-6)
    assert result.commands == 50 and result.detections >= 1 and result.frames_with_obstacles >= 1
    assert result.nearest_ahead_m is not None and 0.1 < result.nearest_ahead_m < 1.5
    out = Recording(tmp_path / "out")
    messages = list(out)
    counts = out.topic_counts
    assert counts["/camera/image"] == counts["/path"] == 50
    assert counts["/detections"] == counts["/detections/mask"] == 50 - result.dark_frames
    found = [m for m in messages if m.topic == "/detections" and m.value["items"]]
    assert found and all(m.log_time_ns >= round((100.0 + 38 / 15 + OFFSET) * 1e9) - 1000 for m in found)
    # the output keeps the input's timestamps: the two open side by side
    inp = [m.log_time_ns for m in Recording(tmp_path / "run", topics=["/camera/image"])]
    assert [m.log_time_ns for m in messages if m.topic == "/camera/image"] == inp
    text = result.format()
    assert "replayed 50 frames" in text and "detections" in text and str(tmp_path / "out") in text


def test_replay_feeds_the_recorded_commands_to_the_odometry(tmp_path):
    write_drive(tmp_path / "run", 20, speed=0.2)
    replay(tmp_path / "run", tmp_path / "out")
    modes = [m.value["mode"] for m in Recording(tmp_path / "out", topics=["/detections"])]
    assert modes[1:] and all(mode in ("moving", "warming") for mode in modes[1:]) and "moving" in modes


def test_replay_of_a_recording_cut_at_random_bytes_replays_the_frames_of_its_complete_chunks(tmp_path):
    [path] = write_drive(tmp_path / "run", 30, chunk_size=40 * 1024)
    with open(path, "rb") as f:
        channels = make_reader(f).get_summary().channels
    frame_channel = next(i for i, c in channels.items() if c.topic == "/camera/image")
    chunks = chunk_messages(path)
    assert len(chunks) >= 4
    data = path.read_bytes()
    rng = np.random.default_rng(7)
    for n, cut in enumerate(sorted(int(c) for c in rng.integers(8, len(data), 6))):
        cut_path = tmp_path / f"cut{n}.mcap"
        cut_path.write_bytes(data[:cut])
        expected = [lt / 1e9 - OFFSET for end, ms in chunks if end <= cut for ch, lt in ms if ch == frame_channel]
        if not expected:
            with pytest.raises(UsageError, match="no camera frames"):
                replay(cut_path, tmp_path / f"out{n}")
            continue
        result = replay(cut_path, tmp_path / f"out{n}")
        assert result.frame_times == pytest.approx(expected, abs=1e-6), cut
        assert result.recovery is not None and "truncated" in result.recovery
        assert sum(1 for _ in Recording(tmp_path / f"out{n}", topics=["/camera/image"])) == len(expected)


def test_replay_of_a_video_resizes_to_the_configured_camera(tmp_path):
    video = tmp_path / "drive.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (640, 480))
    assert writer.isOpened()
    rng = np.random.default_rng(2)
    for k in range(20):
        writer.write(cv2.resize(floor_scene(k, rng), (640, 480)))
    writer.release()
    result = replay(video, tmp_path / "out")
    assert result.kind == "video" and result.frames == 20 and result.resized_from == (640, 480)
    assert result.frame_times == pytest.approx([k / 10 for k in range(20)])
    images = [m for m in Recording(tmp_path / "out") if m.topic == "/camera/image"]
    assert len(images) == 20
    from robot.recording import decode_image

    assert decode_image(images[0].value).shape == (240, 320, 3)
    assert "resized from 640x480" in result.format()


def test_replay_command_prints_a_summary(tmp_path, monkeypatch, capsys):
    write_drive(tmp_path / "run", 5)
    assert cli(monkeypatch, "replay", str(tmp_path / "run"), "--out", str(tmp_path / "out")) == 0
    out = capsys.readouterr().out
    assert "replayed 5 frames" in out and "output:" in out


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: None, r"no such file"),
        (lambda p: p.write_text("just some notes\n"), r"not an MCAP recording, and cv2.VideoCapture cannot read it"),
        (lambda p: p.with_suffix(".mcap").write_bytes(b"garbage garbage garbage"), r"not an MCAP recording \(no MCAP magic"),
    ],
)
def test_bad_inputs_exit_2_with_one_line_naming_the_file(tmp_path, monkeypatch, capsys, make, message):
    target = tmp_path / "input.txt"
    make(target)
    if (tmp_path / "input.mcap").exists():
        target = tmp_path / "input.mcap"
    assert cli(monkeypatch, "replay", str(target), "--out", str(tmp_path / "out")) == 2
    err = one_line_error(capsys)
    assert str(target) in err and re.search(message, err), err


def test_an_output_folder_that_holds_a_recording_is_refused(tmp_path, monkeypatch, capsys):
    write_drive(tmp_path / "run", 3)
    assert cli(monkeypatch, "replay", str(tmp_path / "run"), "--out", str(tmp_path / "run")) == 2
    assert "already holds a recording" in one_line_error(capsys)


def test_a_recording_without_frames_exits_2(tmp_path, monkeypatch, capsys):
    with McapRecorder(tmp_path / "run", blocking=True) as rec:
        rec.write("command", 0.0, Command(0.0, 0.1, 0.0, "path", "follow"))
    assert cli(monkeypatch, "replay", str(tmp_path / "run"), "--out", str(tmp_path / "out")) == 2
    assert "no camera frames on /camera/image" in one_line_error(capsys)


def test_a_bad_config_names_the_file_and_key(tmp_path, monkeypatch, capsys):
    write_drive(tmp_path / "run", 3)
    config = tmp_path / "bad.toml"
    config.write_text("[robot]\ncamera_width_px = 3\n")
    assert cli(monkeypatch, "replay", str(tmp_path / "run"), "--config", str(config), "--out", str(tmp_path / "o")) == 2
    err = one_line_error(capsys)
    assert str(config) in err and "robot.camera_width_px" in err and "got 3" in err


def test_a_camera_size_the_detector_cannot_take_is_a_usage_error(tmp_path, monkeypatch, capsys):
    write_drive(tmp_path / "run", 3)
    config = tmp_path / "odd.toml"
    config.write_text("[robot]\ncamera_width_px = 100\ncamera_height_px = 75\n")
    assert cli(monkeypatch, "replay", str(tmp_path / "run"), "--config", str(config), "--out", str(tmp_path / "o")) == 2
    err = one_line_error(capsys)
    assert "`robot.camera_width_px` x `robot.camera_height_px` = 100x75" in err and "multiple of 8" in err
