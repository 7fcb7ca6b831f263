"""MCAP recordings: every channel round trip, Foxglove schemas, flush, rotation, retention,
a full disk, a slow writer, truncated files, demonstrations."""

from __future__ import annotations

import base64
import builtins
import enum
import errno
import io
import json
import logging
import os
import shutil
import time
from collections import namedtuple
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

import robot.recording as recording
from drivers.types import Frame, Range, RangeState, WheelCommand
from robot.errors import UsageError
from robot.perception.obstacles import Obstacle, Obstacles
from robot.perception.ranging import FloorObstacle, FusedRange
from robot.recording import (
    EncodedImage,
    McapRecorder,
    RecorderLogHandler,
    Recording,
    decode_image,
    prune_runs,
    read_demonstrations,
    read_recording,
    schema_for_dataclass,
    to_json,
)
from robot.state import Command, PathEstimate, SafetyVerdict

try:  # the real validator when it is installed; the structural check below otherwise
    import jsonschema  # type: ignore[import-not-found]
except ImportError:
    jsonschema = None


# -- helpers ------------------------------------------------------------------------------------


def scene(seed: int = 0, shift: int = 0) -> np.ndarray:
    """A 320x240 BGR picture with texture (JPEG-compressible like a real floor)."""
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.uniform(40, 200, (240, 320, 3)).astype(np.float32), (0, 0), 3.0)
    return np.ascontiguousarray(np.roll(base, shift, axis=1).astype(np.uint8))


def frame(t: float, seq: int, bgr: np.ndarray) -> Frame:
    return Frame(t, seq, bgr.copy(), cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))


def obstacles(t: float) -> Obstacles:
    mask = np.zeros((240, 320), np.uint8)
    mask[100:140, 20:60] = 255
    changed = np.zeros((30, 40), bool)
    changed[12:17, 2:8] = True
    items = (
        Obstacle((20, 100, 60, 140), (40.0, 139.0), 30, FloorObstacle(0.6, 0.05, 0.51, 0.12, 0.02)),
        Obstacle((200, 40, 230, 60), (215.0, 59.0), 4, None),
    )
    return Obstacles(t, "static", items, changed, mask, 0.51, 0.02, 3)


TIMING = {
    "overruns": 1,
    "jitter_ms_p99": 0.8,
    "jitter_ms_max": 2.5,
    "tasks": {
        name: {
            "period_ms": period, "ticks": 40, "overruns": 0, "last_ms": 0.3, "p50_ms": 0.2, "p99_ms": 1.1,
            "max_ms": 1.4, "jitter_p99_ms": 0.5, "input_age_p99_ms": {"frame": 35.0},
        }
        for name, period in (("camera", 33.333), ("control", 50.0))
    },
    "dead": [],
}


class Mood(enum.Enum):
    CALM = "calm"
    BUSY = "busy"


@dataclass(frozen=True, slots=True)
class Inner:
    a: float
    b: tuple[int, int]


@dataclass(frozen=True, slots=True)
class Custom:
    """A channel the firmware does not know: nested slots dataclass, enum, tuple, array."""

    t: float
    mood: Mood
    inner: Inner
    maybe: float | None
    names: tuple[str, ...]
    image: np.ndarray


def every_channel(rec: McapRecorder, t: float, i: int) -> None:
    rec.write("frame", t, frame(t, i, scene(0, i)))
    rec.write("range", t, Range(t, RangeState.VALID, 1.25, 0.01))
    rec.write("range", t + 0.001, Range(t + 0.001, RangeState.NO_ECHO))
    rec.write("fused", t, FusedRange(t, RangeState.VALID, 1.2, 0.01, ("sonar", "camera")))
    rec.write("path", t, PathEstimate(t, True, 900, 0.4, 0.02, 0.25, 1.1))
    rec.write("command", t, Command(t, 0.2, -0.1, "path", "follow", t - 0.03))
    rec.write("wheels", t, WheelCommand(t, 0.3, 0.35))
    rec.write("verdict", t, SafetyVerdict(t, ("range_close",), 0.1))
    rec.write("obstacles", t, obstacles(t))
    rec.write("timing", t, TIMING)
    rec.write("log", t, {"level": "WARNING", "name": "robot.app", "message": f"tick {i}"})
    rec.write("status", t, {"state": "driving", "battery_v": None, "uptime_s": 12.5})
    rec.write("pose", t, {"x": 0.1 * i, "y": 0.0, "yaw": 0.01})
    rec.write("custom", t, Custom(t, Mood.BUSY, Inner(1.5, (2, 3)), None, ("a", "b"), np.zeros(3)))


_KEYWORDS = {
    "title", "description", "type", "properties", "required", "items", "enum", "const", "oneOf",
    "minimum", "maximum", "minItems", "maxItems", "contentEncoding", "$comment",
}
_FIELD_TYPES = ("boolean", "string", "number", "integer", "object", "array")


def check_schema(schema: dict, where: str = "$") -> None:
    """``schema`` is a JSON Schema that Foxglove's parser takes (its ``parseJsonSchema``): an
    object with ``properties``, each property one ``type`` (never a list, never "null") or a
    ``oneOf`` of numeric constants, array items of one type other than array, base64 the only
    string encoding."""
    assert set(schema) <= _KEYWORDS, (where, set(schema) - _KEYWORDS)
    assert schema.get("type") == "object" and isinstance(schema.get("properties"), dict), where
    for name, field in schema["properties"].items():
        at = f"{where}.{name}"
        assert set(field) <= _KEYWORDS, (at, set(field) - _KEYWORDS)
        if "oneOf" in field:
            assert all(isinstance(alt.get("const"), int) and "title" in alt for alt in field["oneOf"]), at
            continue
        kind = field.get("type")
        assert kind in _FIELD_TYPES, (at, kind)
        if kind == "string":
            assert field.get("contentEncoding") in (None, "base64"), at
        elif kind == "object":
            check_schema(field, at)
        elif kind == "array":
            item = field["items"]
            assert item.get("type") in _FIELD_TYPES[:-1], (at, item)
            if item["type"] == "object":
                check_schema(item, f"{at}[]")
            assert "contentEncoding" not in item, at


def _is_type(value, kind: str) -> bool:
    return {
        "object": isinstance(value, dict),
        "array": isinstance(value, list),
        "string": isinstance(value, str),
        "number": isinstance(value, int | float) and not isinstance(value, bool),
        "integer": isinstance(value, int) and not isinstance(value, bool),
        "boolean": isinstance(value, bool),
        "null": value is None,
    }[kind]


def validate(value, schema: dict, where: str = "$") -> None:
    """Validate ``value`` against ``schema`` (the keywords of :func:`check_schema`)."""
    if jsonschema is not None:
        jsonschema.validate(value, schema)
        return
    if "type" in schema:
        types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        assert any(_is_type(value, k) for k in types), f"{where}: {value!r} is not {types}"
    if "enum" in schema:
        assert value in schema["enum"], f"{where}: {value!r} not in {schema['enum']}"
    if "const" in schema:
        assert value == schema["const"], where
    if "minimum" in schema and _is_type(value, "number"):
        assert value >= schema["minimum"], where
    if "maximum" in schema and _is_type(value, "number"):
        assert value <= schema["maximum"], where
    if isinstance(value, dict):
        for key in schema.get("required", []):
            assert key in value, f"{where}: missing {key}"
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                validate(value[key], sub, f"{where}.{key}")
    if isinstance(value, list):
        assert len(value) >= schema.get("minItems", 0) and len(value) <= schema.get("maxItems", len(value)), where
        if "items" in schema:
            for i, item in enumerate(value):
                validate(item, schema["items"], f"{where}[{i}]")
    for key, need in (("anyOf", 1), ("oneOf", 1)):
        if key in schema:
            ok = 0
            for sub in schema[key]:
                try:
                    validate(value, sub, where)
                    ok += 1
                except AssertionError:
                    pass
            assert ok >= need and (key == "anyOf" or ok == 1), f"{where}: {value!r} matches {ok} of {key}"


def official_messages(path: Path):
    """(schema, channel, message) of a complete file, through mcap's seeking reader (summary)."""
    with open(path, "rb") as f:
        return list(make_reader(f).iter_messages(log_time_order=False))


def chunk_messages(path: Path) -> list[tuple[int, list[tuple[int, int]]]]:
    """Per chunk of a complete file: (end offset, [(channel id, log time) of its messages])."""
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    out = []
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        start, length = index.chunk_start_offset, index.chunk_length
        chunk = next(StreamReader(io.BytesIO(data[start : start + length]), skip_magic=True, emit_chunks=True).records)
        assert isinstance(chunk, Chunk)
        messages = [(r.channel_id, r.log_time) for r in breakup_chunk(chunk) if isinstance(r, Message)]
        out.append((start + length, messages))
    return out


def messages_on_disk(path: Path) -> int:
    """Messages readable now from a recording being written (-1 before its file exists)."""
    try:
        return sum(1 for _ in Recording(path))
    except UsageError:
        return -1


def wait_for(condition, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


# -- round trip ---------------------------------------------------------------------------------


def test_every_channel_round_trips_with_valid_schemas(tmp_path):
    with McapRecorder(tmp_path, frame_every=1, time_offset_s=1.7e9) as rec:
        for i in range(3):
            every_channel(rec, 10.0 + 0.1 * i, i)
    assert rec.recording_stopped is None and not rec.dropped and not rec.encode_errors
    [path] = rec.files
    assert path.name == "recording-0000.mcap"

    # the official reader (seeking, through the summary) reads the file; every schema is a
    # JSON Schema and every message validates against its channel's schema
    seen = {}
    for schema, channel, message in official_messages(path):
        assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
        body = json.loads(message.data)
        schema_doc = json.loads(schema.data)
        check_schema(schema_doc)
        validate(body, schema_doc)
        assert message.log_time == message.publish_time
        seen.setdefault(channel.topic, (schema.name, []))[1].append((message.log_time, body))
    assert set(seen) == {
        "/camera/image", "/range", "/range/fused", "/path", "/command", "/wheels", "/safety", "/detections",
        "/detections/mask", "/timing", "/log", "/status", "/pose", "/custom",
    }
    names = {topic: name for topic, (name, _) in seen.items()}
    assert names["/camera/image"] == names["/detections/mask"] == "foxglove.CompressedImage"
    assert names["/log"] == "foxglove.Log"
    assert names["/range"] == "robot.Range" and names["/safety"] == "robot.SafetyVerdict"
    assert names["/custom"] == "robot.Custom" and names["/timing"] == "robot.timing"

    # values: what to_json makes of them, at Unix time = loop time + offset
    log_time, body = seen["/range"][1][0]
    assert log_time == round((10.0 + 1.7e9) * 1e9)
    assert body == {"t": 10.0, "state": "valid", "range_m": 1.25, "sigma_m": 0.01}
    no_echo = seen["/range"][1][1][1]
    assert no_echo["state"] == "no_echo" and "range_m" not in no_echo  # None: left out
    assert seen["/command"][1][0][1] == to_json(Command(10.0, 0.2, -0.1, "path", "follow", 10.0 - 0.03))
    assert seen["/range/fused"][1][0][1]["sources"] == ["sonar", "camera"]
    assert seen["/safety"][1][0][1]["reasons"] == ["range_close"]
    det = seen["/detections"][1][0][1]
    assert det["mode"] == "static" and det["ahead_m"] == 0.51 and det["changed_blocks"] == 30
    assert det["mask_pixels"] == 40 * 40 and "mask" not in det and "changed" not in det
    assert det["items"][0]["floor"]["distance_m"] == 0.51 and "floor" not in det["items"][1]
    assert det["items"][0]["bbox"] == [20, 100, 60, 140]
    assert seen["/timing"][1][0][1]["tasks"]["camera"]["period_ms"] == 33.333
    assert seen["/status"][1][0][1] == {"state": "driving", "uptime_s": 12.5, "t": 10.0}
    custom = seen["/custom"][1][2][1]
    assert custom == {"t": 10.2, "mood": "busy", "inner": {"a": 1.5, "b": [2, 3]}, "names": ["a", "b"]}

    # Foxglove's image and log messages
    image = seen["/camera/image"][1][1][1]
    assert set(image) == {"timestamp", "frame_id", "data", "format"} and image["format"] == "jpeg"
    stamp_ns = image["timestamp"]["sec"] * 10**9 + image["timestamp"]["nsec"]
    assert stamp_ns == seen["/camera/image"][1][1][0]
    decoded = decode_image(image)
    assert decoded.shape == (240, 320, 3) and np.abs(decoded.astype(int) - scene(0, 1)).mean() < 3.0
    mask = seen["/detections/mask"][1][0][1]
    assert mask["format"] == "png"
    assert np.array_equal(decode_image(mask, color=False), obstacles(0).mask)  # PNG: lossless
    log = seen["/log"][1][2][1]
    assert log["level"] == 3 and log["name"] == "robot.app" and log["message"] == "tick 2"

    # our own streaming reader gives the same messages in the same order
    ours = [(m.topic, m.log_time_ns) for m in read_recording(path)]
    assert ours == [(c.topic, m.log_time) for _s, c, m in official_messages(path)]


def test_frame_every_keeps_every_nth_frame_and_mask(tmp_path):
    with McapRecorder(tmp_path, frame_every=3, blocking=True) as rec:
        for i in range(10):
            rec.write("frame", i / 30, frame(i / 30, i, scene(1)))
            rec.write("obstacles", i / 30, obstacles(i / 30))
    counts = Recording(tmp_path)
    times = [(m.topic, m.log_time_ns) for m in counts]
    assert sum(1 for topic, _ in times if topic == "/camera/image") == 4  # frames 0, 3, 6, 9
    assert sum(1 for topic, _ in times if topic == "/detections/mask") == 4
    assert sum(1 for topic, _ in times if topic == "/detections") == 10


def test_json_conversion_of_slots_dataclasses_enums_and_arrays():
    value = Custom(1.0, Mood.CALM, Inner(float("nan"), (1, 2)), 2.5, (), np.ones(4))
    assert to_json(value) == {"t": 1.0, "mood": "calm", "inner": {"b": [1, 2]}, "maybe": 2.5, "names": []}
    assert to_json({"n": np.int64(3), "x": np.float32(0.5), "arr": np.zeros(2), "p": Path("/a"), "no": None}) == {
        "n": 3, "x": 0.5, "p": "/a"
    }
    assert to_json([1.0, float("inf"), None]) == [1.0, None, None]
    schema = schema_for_dataclass(Custom)
    check_schema(schema)
    assert schema["properties"]["mood"] == {"type": "string", "enum": ["calm", "busy"]}
    assert schema["properties"]["maybe"] == {"type": "number"}
    assert schema["properties"]["names"] == {"type": "array", "items": {"type": "string"}}
    assert schema["properties"]["inner"]["properties"]["b"]["minItems"] == 2
    assert "image" not in schema["properties"]
    # outside what Foxglove parses: left out of the schema (the values are still written)
    assert recording.schema_for_type(int | str) is None
    assert recording.schema_for_type(tuple[tuple[int, int], ...]) is None
    assert recording.schema_for_type(tuple[int, str]) is None
    assert recording.schema_for_value({"a": [], "b": None, "c": [[1]], "d": 2}) == {
        "type": "object", "properties": {"d": {"type": "number"}}
    }
    with pytest.raises(TypeError, match="cannot record a object"):
        to_json(object())


def test_a_value_that_cannot_be_encoded_is_counted_and_the_rest_is_written(tmp_path, caplog):
    with McapRecorder(tmp_path, blocking=True) as rec:
        rec.write("weird", 0.0, {"thing": object()})
        rec.write("weird", 0.1, {"thing": object()})
        rec.write("range", 0.2, Range(0.2, RangeState.FAILED))
    assert rec.encode_errors["weird"] == 2 and rec.recording_stopped is None
    assert [m.topic for m in Recording(tmp_path)] == ["/range"]
    assert sum("cannot encode" in r.getMessage() for r in caplog.records) == 1  # logged once


def test_encoded_images_are_written_as_they_are(tmp_path):
    ok, jpeg = cv2.imencode(".jpg", scene(2))
    with McapRecorder(tmp_path, frame_every=1, blocking=True) as rec:
        rec.write("frame", 1.0, EncodedImage(1.0, jpeg.tobytes()))
    [message] = list(Recording(tmp_path))
    assert base64.b64decode(message.value["data"]) == jpeg.tobytes()


def test_log_handler_records_log_lines(tmp_path):
    logger = logging.getLogger("robot.test_recording")
    with McapRecorder(tmp_path, blocking=True) as rec:
        handler = RecorderLogHandler(rec, now=lambda: 5.0)
        logger.addHandler(handler)
        try:
            logger.error("motor link lost: %s", "timeout")
        finally:
            logger.removeHandler(handler)
    [message] = list(Recording(tmp_path))
    assert message.topic == "/log" and message.schema == "foxglove.Log"
    assert message.value["level"] == 4 and message.value["message"] == "motor link lost: timeout"
    assert message.value["name"] == "robot.test_recording" and message.value["line"] > 0


# -- flush, rotation ----------------------------------------------------------------------------


def test_messages_are_on_disk_within_flush_s_while_the_recorder_is_open(tmp_path):
    rec = McapRecorder(tmp_path, flush_s=0.1, chunk_size=1 << 20)  # chunks far larger than the data
    try:
        for i in range(20):
            rec.write("range", i * 0.05, Range(i * 0.05, RangeState.VALID, 1.0))

        wait_for(lambda: messages_on_disk(tmp_path) == 20, timeout=2.0)
        early = Recording(tmp_path)
        list(early)
        assert early.truncated and early.reports[0].problem == "truncated"  # no footer yet: still open
        for i in range(20, 30):
            rec.write("range", i * 0.05, Range(i * 0.05, RangeState.VALID, 1.0))
        wait_for(lambda: messages_on_disk(tmp_path) == 30, timeout=2.0)
    finally:
        rec.close()
    done = Recording(tmp_path)
    assert sum(1 for _ in done) == 30 and not done.truncated


def test_files_rotate_by_size_and_read_back_in_order(tmp_path):
    limit_mb = 0.1
    with McapRecorder(tmp_path, frame_every=1, max_file_mb=limit_mb, chunk_size=16 * 1024, blocking=True) as rec:
        for i in range(40):
            rec.write("frame", i / 10, frame(i / 10, i, scene(3, 5 * i)))
            rec.write("range", i / 10, Range(i / 10, RangeState.VALID, 1.0))
    names = [p.name for p in rec.files]
    assert len(names) >= 3 and names == [f"recording-{k:04d}.mcap" for k in range(len(names))]
    for p in rec.files[:-1]:
        assert limit_mb * 1e6 <= p.stat().st_size <= limit_mb * 1e6 + 16 * 1024 + 64 * 1024
    read = Recording(tmp_path)
    messages = list(read)
    assert not read.truncated and len(read.reports) == len(names)
    assert [r.metadata["file_index"] for r in read.reports] == [str(k) for k in range(len(names))]
    times = [m.log_time_ns for m in messages if m.topic == "/range"]
    assert len(times) == 40 and times == sorted(times)
    assert sum(m.topic == "/camera/image" for m in messages) == 40


# -- retention ----------------------------------------------------------------------------------


def make_run(root: Path, name: str, age_s: float, size_mb: float) -> Path:
    run = root / name
    run.mkdir(parents=True)
    with open(run / "recording-0000.mcap", "wb") as f:
        f.truncate(int(size_mb * 1e6))
    then = time.time() - age_s
    os.utime(run, (then, then))
    return run


def test_prune_runs_keeps_the_newest_within_both_bounds_and_never_the_current(tmp_path):
    runs = tmp_path / "runs"
    oldest = make_run(runs, "a", 400, 1.0)
    b = make_run(runs, "b", 300, 1.0)
    c = make_run(runs, "c", 200, 1.0)
    d = make_run(runs, "d", 100, 1.0)
    other = runs / "notes"
    other.mkdir()
    (other / "readme.txt").write_text("not a run")
    (runs / "loose.txt").write_text("x")

    assert prune_runs(runs, keep_runs=2, keep_mb=1e6, current=oldest) == [b, c]
    assert oldest.exists() and d.exists() and other.exists() and (runs / "loose.txt").exists()

    e = make_run(runs, "e", 50, 1.5)
    # 4 MB in a, d, e: a is current, so d goes, then 2.5 MB <= 3 MB
    assert prune_runs(runs, keep_runs=10, keep_mb=3.0, current=oldest) == [d]
    assert prune_runs(runs, keep_runs=10, keep_mb=3.0) == []
    assert prune_runs(runs, keep_runs=1, keep_mb=1e6) == [oldest]
    assert sorted(p.name for p in runs.iterdir()) == ["e", "loose.txt", "notes"]
    assert prune_runs(tmp_path / "missing", 1, 10.0) == []
    assert e.exists()
    # a new run folder, still empty, counts: keep_runs=1 leaves only it
    new = runs / "f"
    new.mkdir()
    assert prune_runs(runs, keep_runs=1, keep_mb=1e6, current=new) == [e]
    assert new.exists()


# -- a full disk --------------------------------------------------------------------------------


class DiskFillsUp:
    """A file whose disk is full once ``limit`` bytes are in it."""

    def __init__(self, path, limit: int) -> None:
        self.f = builtins.open(path, "wb")
        self.limit = limit

    def write(self, data) -> int:
        if self.f.tell() + len(data) > self.limit:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self.f.write(data)

    def tell(self) -> int:
        return self.f.tell()

    def flush(self) -> None:
        self.f.flush()

    def fileno(self) -> int:
        return self.f.fileno()

    def close(self) -> None:
        self.f.close()

    @property
    def closed(self) -> bool:
        return self.f.closed


def test_a_full_disk_stops_recording_with_one_warning_and_write_keeps_working(tmp_path, monkeypatch, caplog):
    def fake_open(path, mode="r", *args, **kwargs):
        return DiskFillsUp(path, 200_000) if mode == "wb" else builtins.open(path, mode, *args, **kwargs)

    monkeypatch.setattr(recording, "open", fake_open, raising=False)
    rec = McapRecorder(tmp_path, frame_every=1, chunk_size=32 * 1024, flush_s=0.05)
    for i in range(60):
        rec.write("frame", i / 30, frame(i / 30, i, scene(4, 3 * i)))
        time.sleep(0.002)
    wait_for(lambda: rec.recording_stopped is not None)
    assert "ENOSPC" in rec.recording_stopped and "recording-0000.mcap" in rec.recording_stopped
    started = time.perf_counter()
    for i in range(1000):  # the loop keeps writing: nothing raises, nothing waits
        rec.write("range", 3.0 + i, Range(3.0 + i, RangeState.VALID, 1.0))
    assert time.perf_counter() - started < 0.2
    rec.close()
    warnings = [r for r in caplog.records if "recording stopped" in r.getMessage()]
    assert len(warnings) == 1 and warnings[0].levelno == logging.WARNING
    assert rec.status()["recording_stopped"] == rec.recording_stopped and not rec.status()["recording"]
    monkeypatch.undo()
    # what reached the disk is readable up to its last complete chunk
    read = Recording(rec.files[0])
    frames = sum(1 for _ in read)
    assert 0 < frames < 60 and read.truncated and read.reports[0].bytes_read <= 200_000


def test_free_space_below_the_floor_stops_recording_and_closes_the_file_cleanly(tmp_path, monkeypatch):
    Usage = namedtuple("Usage", "total used free")
    free = {"mb": 1000.0}
    monkeypatch.setattr(shutil, "disk_usage", lambda path: Usage(10**12, 0, int(free["mb"] * 1e6)))
    rec = McapRecorder(tmp_path, flush_s=0.05, min_free_mb=200.0)
    for i in range(10):
        rec.write("range", i * 0.1, Range(i * 0.1, RangeState.VALID, 1.0))
    wait_for(lambda: messages_on_disk(tmp_path) == 10)
    free["mb"] = 150.0
    wait_for(lambda: rec.recording_stopped is not None)
    assert "150 MB, below [service] min_free_mb = 200 MB" in rec.recording_stopped
    rec.write("range", 2.0, Range(2.0, RangeState.VALID, 1.0))
    rec.close()
    read = Recording(tmp_path)
    assert sum(1 for _ in read) == 10 and not read.truncated  # finished with its summary and footer


def test_no_room_at_the_start_means_no_recording_and_no_error(tmp_path, monkeypatch):
    Usage = namedtuple("Usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: Usage(10**12, 0, 10**6))
    with McapRecorder(tmp_path / "run", min_free_mb=200.0) as rec:
        rec.write("range", 0.0, Range(0.0, RangeState.VALID, 1.0))
        wait_for(lambda: rec.recording_stopped is not None)
    assert "min_free_mb" in rec.recording_stopped and rec.files == []


# -- a slow writer ------------------------------------------------------------------------------


def test_write_never_blocks_when_the_writer_thread_is_slow(tmp_path, monkeypatch):
    real = recording._Encoder.encode

    def slow(self, *args, **kwargs):
        time.sleep(0.02)
        return real(self, *args, **kwargs)

    monkeypatch.setattr(recording._Encoder, "encode", slow)
    rec = McapRecorder(tmp_path, frame_every=1, queue_size=8, max_queued_frames=2)
    picture = frame(0.0, 0, scene(5))
    longest = total = 0.0
    for i in range(2000):
        value = Range(i * 0.01, RangeState.VALID, 1.0)
        t0 = time.perf_counter()
        rec.write("range", i * 0.01, value)
        if i % 10 == 0:
            rec.write("frame", i * 0.01, picture)
        spent = time.perf_counter() - t0
        longest, total = max(longest, spent), total + spent
    rec.close()
    # a write that waited for the writer would wait >= 20 ms each time: 2000 of them, 40 s
    assert total < 1.0 and longest < 0.1, (total, longest)
    assert rec.dropped["range"] > 1500 and rec.dropped["frame"] > 150
    written = sum(1 for _ in Recording(tmp_path))
    assert written == 2200 - sum(rec.dropped.values()) == rec.messages_written


# -- reading truncated and bad files ------------------------------------------------------------


def test_a_file_cut_at_any_byte_is_read_up_to_its_last_complete_chunk(tmp_path):
    with McapRecorder(tmp_path / "run", frame_every=1, chunk_size=24 * 1024, blocking=True) as rec:
        for i in range(40):
            rec.write("frame", i / 30, frame(i / 30, i, scene(6, 4 * i)))
            rec.write("command", i / 30, Command(i / 30, 0.1, 0.0, "operator", "teleop"))
    [path] = rec.files
    chunks = chunk_messages(path)
    assert len(chunks) >= 5
    data = path.read_bytes()
    rng = np.random.default_rng(42)
    cuts = [int(c) for c in rng.integers(8, len(data), 12)] + [chunks[0][0], chunks[2][0] - 1, chunks[2][0]]
    for cut in cuts:
        cut_path = tmp_path / f"cut-{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        expected = [log_time for end, messages in chunks if end <= cut for _channel, log_time in messages]
        read = Recording(cut_path)
        got = [m.log_time_ns for m in read]
        assert got == expected, cut
        [report] = read.reports
        assert not report.complete and report.problem == "truncated" and report.messages == len(expected)
        assert report.bytes_read <= cut and "truncated" in read.describe()


def test_a_corrupt_chunk_ends_the_file_there(tmp_path):
    with McapRecorder(tmp_path / "run", frame_every=1, chunk_size=24 * 1024, blocking=True) as rec:
        for i in range(30):
            rec.write("frame", i / 30, frame(i / 30, i, scene(7, 4 * i)))
    [path] = rec.files
    chunks = chunk_messages(path)
    data = bytearray(path.read_bytes())
    data[chunks[1][0] + 200] ^= 0xFF  # inside the third chunk's compressed data
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    read = Recording(bad)
    got = [m.log_time_ns for m in read]
    assert got == [lt for _end, messages in chunks[:2] for _c, lt in messages]
    assert "corrupt" in read.reports[0].problem


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "not an MCAP recording (empty)"),
        (b"\x89MC", "not an MCAP recording (3 bytes, cut inside the MCAP magic)"),
        (b"hello\n", "not an MCAP recording (no MCAP magic at the start)"),
        (b"hello, this is text and not a recording", "not an MCAP recording (no MCAP magic at the start)"),
    ],
)
def test_files_that_are_not_mcap_are_named_in_one_line(tmp_path, content, message):
    path = tmp_path / "x.mcap"
    path.write_bytes(content)
    with pytest.raises(UsageError) as err:
        Recording(path)
    assert str(path) in str(err.value) and message in str(err.value) and "\n" not in str(err.value)


def test_missing_paths_and_empty_folders_are_usage_errors(tmp_path):
    with pytest.raises(UsageError, match="no such recording"):
        Recording(tmp_path / "nope.mcap")
    with pytest.raises(UsageError, match="no .mcap recording in this folder"):
        Recording(tmp_path)


# -- demonstrations -----------------------------------------------------------------------------


def test_demonstrations_pair_each_frame_with_the_command_in_force(tmp_path):
    commands = {0.05: (0.1, 0.0, "operator"), 0.32: (0.2, 0.5, "operator"), 0.6: (0.0, 0.0, "safety")}
    with McapRecorder(tmp_path, frame_every=1, blocking=True, time_offset_s=1.6e9) as rec:
        events = [(round(0.1 * i, 3), "frame") for i in range(10)] + [(t, "command") for t in commands]
        for t, kind in sorted(events, key=lambda e: (e[0], e[1] == "frame")):
            if kind == "frame":
                rec.write("frame", t, frame(t, int(t * 10), scene(8, int(t * 100))))
            else:
                v, w, source = commands[t]
                rec.write("command", t, Command(t, v, w, source, "key"))
    demos = list(read_demonstrations(tmp_path))
    assert [round(d.t, 3) for d in demos] == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]  # none before 0.05
    assert [(d.linear_m_s, d.source) for d in demos[:5]] == [(0.1, "operator")] * 3 + [(0.2, "operator")] * 2
    assert all(d.linear_m_s == 0.0 and d.source == "safety" for d in demos[5:])
    assert demos[3].angular_rad_s == 0.5
    assert demos[0].bgr.shape == (240, 320, 3) and np.abs(demos[0].bgr.astype(int) - scene(8, 10)).mean() < 3.0
    operator = list(read_demonstrations(tmp_path, sources={"operator"}))
    assert len(operator) == 5


# -- a process killed while recording -----------------------------------------------------------

_CHILD = """
import sys, time
from drivers.types import Range, RangeState
from robot.recording import McapRecorder
rec = McapRecorder(sys.argv[1], flush_s=float(sys.argv[2]), time_offset_s=0.0)
print("ready", flush=True)
while True:
    t = time.time()
    rec.write("range", t, Range(t, RangeState.VALID, 1.0))
    time.sleep(0.005)
"""


def test_a_recorder_killed_mid_drive_loses_at_most_about_flush_s(tmp_path):
    """SIGKILL leaves the file without its summary or footer, like a power cut (the fsync each
    flush is what carries the same bound through a real power cut)."""
    import subprocess
    import sys

    flush_s = 0.25
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(tmp_path), str(flush_s)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout.readline().strip() == "ready"
        time.sleep(1.5)
    finally:
        child.kill()
        killed_at = time.time()
        child.wait(timeout=10)
    read = Recording(tmp_path)
    times = [m.value["t"] for m in read]
    assert read.truncated and len(times) > 100
    lost_s = killed_at - times[-1]
    assert 0 <= lost_s < flush_s + 0.5, lost_s
    assert all(b > a for a, b in zip(times, times[1:], strict=False))
