"""``robot report``: the PNG plots and the one-page HTML summary of a run folder."""

from __future__ import annotations

import json
import re

import pytest

import robot.commands
from robot.cli import main
from robot.recording import McapRecorder
from robot.report import write_report
from robot.state import Command, SafetyVerdict
from tests.test_recording import TIMING, every_channel

PNG = b"\x89PNG\r\n\x1a\n"
PLOTS = ["trajectory.png", "range.png", "commands.png", "timing.png", "detections.png"]


class Without:
    """A recorder that leaves out some channels."""

    def __init__(self, recorder, *channels: str) -> None:
        self.recorder = recorder
        self.channels = set(channels)

    def write(self, channel, t, value) -> None:
        if channel not in self.channels:
            self.recorder.write(channel, t, value)


def write_run(run, *, n: int = 30, pose: bool = True) -> None:
    with McapRecorder(run, frame_every=5, chunk_size=16 * 1024, blocking=True) as recorder:
        rec = recorder if pose else Without(recorder, "pose")
        for i in range(n):
            t = 0.1 * i
            every_channel(rec, t, i)
            stopped = 10 <= i < 14
            rec.write("verdict", t, SafetyVerdict(t, ("range_close",) if stopped else ()))
            rec.write("command", t + 0.01, Command(t + 0.01, 0.0 if stopped else 0.2, 0.1, "safety" if stopped else "path", "x"))
            timing = json.loads(json.dumps(TIMING))
            timing["tasks"]["camera"]["last_ms"] = 0.2 + 0.01 * i
            rec.write("timing", t, timing)
            rec.write("pose", t, {"x": 0.05 * i, "y": 0.01 * i * i, "yaw": 0.0})
    (run / "summary.json").write_text(json.dumps({"world": "office", "distance_m": 1.23, "loop": {"overruns": 2}}))


def test_report_writes_every_plot_and_a_page_that_links_them(tmp_path):
    run = tmp_path / "run"
    write_run(run)
    report = write_report(run)
    assert report.out_dir == run / "report" and report.missing == []
    assert [p.name for p in report.plots] == PLOTS
    for name in PLOTS:
        data = (run / "report" / name).read_bytes()
        assert data.startswith(PNG) and len(data) > 5000
    page = report.html.read_text()
    assert re.findall(r"<img src='([^']+)'", page) == PLOTS  # relative links next to the page
    assert "<th>distance_m</th><td>1.23</td>" in page and "<th>loop.overruns</th><td>2</td>" in page
    assert "<th>/camera/image</th><td>" in page and "robot.app: tick 3" in page  # warnings logged
    assert report.data.stops and report.data.stops[0][1] == "range_close"
    assert len(report.data.timing["camera"]) == 60 and report.data.periods_ms["control"] == 50.0
    assert not report.recording.truncated


def test_missing_topics_are_named_and_a_cut_short_file_is_reported(tmp_path):
    run = tmp_path / "run"
    write_run(run, pose=False)
    [path] = list(run.glob("*.mcap"))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    report = write_report(run, tmp_path / "elsewhere")
    assert report.out_dir == tmp_path / "elsewhere"
    assert "trajectory.png" not in [p.name for p in report.plots] and report.missing[0].startswith("trajectory")
    page = report.html.read_text()
    assert "Not plotted: trajectory (no /pose in the recording)" in page
    assert "Cut short:" in page and "truncated" in page
    assert (tmp_path / "elsewhere" / "range.png").read_bytes().startswith(PNG)


def test_report_command(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    write_run(run, n=5)
    monkeypatch.setattr(robot.commands, "MODULES", ("replay", "report"))
    assert main(["report", str(run)]) == 0
    out = capsys.readouterr().out
    assert "report.html (5 plots" in out


def cut_to_nothing(run):
    write_run(run, n=3)
    [path] = list(run.glob("*.mcap"))
    path.write_bytes(path.read_bytes()[:300])
    return run


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda d: d, "no such recording"),
        (cut_to_nothing, "no message could be read (recording-0000.mcap: truncated"),
        (lambda d: (d.mkdir(), d)[1], "no .mcap recording in this folder"),
        (lambda d: (d.mkdir(), (d / "recording-0000.mcap").write_text("not mcap"), d)[2], "not an MCAP recording"),
    ],
)
def test_bad_run_folders_exit_2_with_one_line(tmp_path, monkeypatch, capsys, make, message):
    target = make(tmp_path / "run")
    monkeypatch.setattr(robot.commands, "MODULES", ("replay", "report"))
    assert main(["report", str(target)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("robot: error: ") and "\n" not in err and message in err and str(target) in err
