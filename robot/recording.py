"""MCAP recordings of drives: the writer the firmware records into, the readers, retention.

:class:`McapRecorder` implements the :class:`robot.record.Recorder` protocol. ``write()`` is
called from the loop thread and never blocks or raises: it puts the value on a bounded queue
(a full queue drops the value and counts the drop); a writer thread converts values to JSON or
JPEG/PNG images and writes them with the ``mcap`` package's chunked :class:`mcap.writer.Writer`.
Every ``flush_s`` the writer thread ends the open chunk (``Writer.flush()``) and ``fsync``\\ s
the file, so a power cut loses at most the last ``flush_s`` (plus the queue, well under a
second); a file larger than ``max_file_mb`` is closed and the next one started. A full disk
(``ENOSPC``) or free space below ``min_free_mb`` stops the recording, never the robot:
:attr:`McapRecorder.recording_stopped` says why.

:func:`read_recording` reads one file or a run folder's files in order with mcap's streaming
(non-seeking) reader, which needs no summary section: a file cut short by a power cut is read
up to its last complete chunk, and the reader says how much it recovered.
:func:`read_demonstrations` pairs each recorded frame with the command in force at that frame,
for behaviour cloning. The format is described in ``docs/recordings.md``.
"""

from __future__ import annotations

import base64
import dataclasses
import enum
import errno
import json
import logging
import math
import os
import queue
import shutil
import threading
import time
import types
import typing
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np
from mcap.exceptions import EndOfFile, InvalidMagic, McapError, RecordLengthLimitExceeded
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from robot.errors import UsageError

log = logging.getLogger(__name__)

#: the 8 bytes every MCAP file starts (and ends) with
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: name of the metadata record each file carries (values are strings)
METADATA_NAME = "robot.recording"
#: what the writer library field of each file's header says
LIBRARY = "robot-firmware"
FILE_PATTERN = "recording-{index:04d}.mcap"

#: firmware channel -> MCAP topic; any other channel is recorded on ``/<channel>``
TOPICS: dict[str, str] = {
    "frame": "/camera/image",
    "range": "/range",
    "fused": "/range/fused",
    "path": "/path",
    "command": "/command",
    "wheels": "/wheels",
    "verdict": "/safety",
    "obstacles": "/detections",
    "timing": "/timing",
    "log": "/log",
    "status": "/status",
    "pose": "/pose",
    "place": "/place",
    "objects": "/objects",
    "tracks": "/tracks",
    "localize": "/localize",
}
#: the topic the obstacle mask goes to (written with ``obstacles``)
MASK_TOPIC = "/detections/mask"

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}

#: Foxglove's ``foxglove.CompressedImage`` (JSON encoding: ``data`` is base64)
COMPRESSED_IMAGE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of image"},
        "frame_id": {"type": "string", "description": "Frame of reference for the image"},
        "data": {"type": "string", "contentEncoding": "base64", "description": "Compressed image data"},
        "format": {"type": "string", "description": "Image format: jpeg, png, webp, avif"},
    },
}

#: Foxglove's ``foxglove.Log``
LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of log message"},
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [
                {"title": name, "const": value}
                for name, value in (("UNKNOWN", 0), ("DEBUG", 1), ("INFO", 2), ("WARNING", 3), ("ERROR", 4), ("FATAL", 5))
            ],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
}

_LOG_LEVELS = {"DEBUG": 1, "INFO": 2, "WARNING": 3, "WARN": 3, "ERROR": 4, "CRITICAL": 5, "FATAL": 5}


@dataclass(frozen=True, slots=True)
class EncodedImage:
    """An image that is already compressed (``format`` "jpeg" or "png"), written as is.

    Written on the ``frame`` channel it goes to ``/camera/image`` without re-encoding
    (``robot replay`` copies a recording's JPEGs this way)."""

    t: float
    data: bytes
    format: str = "jpeg"
    frame_id: str = "camera"


# -- values to JSON and their schemas ---------------------------------------------------------
#
# The schemas keep to what Foxglove's JSON Schema parser takes: every object has "type":
# "object" and "properties"; every property has one "type" (boolean, string, number, integer,
# object, array) or is a "oneOf" of numeric constants; array items have one type other than
# array. No "null" type, no type lists, no "anyOf": Foxglove rejects a channel whose schema has
# any of them. So a field whose value is None (or a NaN) is left out of the message instead of
# written as null, and a field of a type outside that subset is written but left out of the
# schema (JSON Schema allows properties it does not list).

#: field names per dataclass type (``dataclasses.fields`` is slow to call per value)
_FIELD_NAMES: dict[type, tuple[str, ...]] = {}


def _omitted(v: Any) -> bool:
    return v is None or isinstance(v, np.ndarray) or (isinstance(v, float) and not math.isfinite(v))


def to_json(value: Any) -> Any:
    """A JSON-ready copy of ``value``: dataclasses (``slots`` and nested ones too) and dicts
    become objects, tuples and lists arrays, enums their value, numpy scalars Python numbers.
    In objects, fields that are None, NaN, infinite or numpy arrays are left out; inside an
    array a None or non-finite number becomes ``null``."""
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, enum.Enum):
        return to_json(value.value)
    if isinstance(value, np.generic):
        return to_json(value.item())
    names = _FIELD_NAMES.get(type(value))
    if names is None and dataclasses.is_dataclass(value) and not isinstance(value, type):
        names = _FIELD_NAMES[type(value)] = tuple(f.name for f in dataclasses.fields(value))
    if names is not None:
        return {name: to_json(v) for name in names if not _omitted(v := getattr(value, name))}
    if isinstance(value, dict):
        return {str(k): to_json(v) for k, v in value.items() if not _omitted(v)}
    if isinstance(value, list | tuple):
        return [to_json(v) for v in value if not isinstance(v, np.ndarray)]
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot record a {type(value).__name__} as JSON")


_PRIMITIVES: dict[type, str] = {bool: "boolean", int: "integer", float: "number", str: "string"}


def schema_for_type(tp: Any) -> dict[str, Any] | None:
    """The JSON Schema of values of type ``tp`` as :func:`to_json` writes them, within the
    subset Foxglove reads; ``None`` for a type left out of the schema (numpy arrays, ``Any``,
    unions of several types, arrays of arrays)."""
    if tp in _PRIMITIVES:
        return {"type": _PRIMITIVES[tp]}
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        values = [to_json(m.value) for m in tp]
        kinds = {_json_type(v) for v in values}
        return {"type": kinds.pop(), "enum": values} if len(kinds) == 1 else None
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return schema_for_dataclass(tp)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union or isinstance(tp, types.UnionType):
        # X | None: the schema of X (a None is left out of the message)
        options = [a for a in args if a is not type(None)]
        return schema_for_type(options[0]) if len(options) == 1 else None
    if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
        items = [schema_for_type(a) for a in args]
        if not items or any(i != items[0] for i in items):
            return None
        return _array_of(items[0], size=len(items))
    if origin in (tuple, list) or tp in (tuple, list):
        return _array_of(schema_for_type(args[0])) if args else None
    if origin is dict or tp is dict:
        return {"type": "object", "properties": {}}
    return None


def _array_of(item: dict[str, Any] | None, *, size: int | None = None) -> dict[str, Any] | None:
    if item is None or item.get("type") not in ("boolean", "string", "number", "integer", "object"):
        return None
    out: dict[str, Any] = {"type": "array", "items": item}
    if size is not None:
        out["minItems"] = out["maxItems"] = size
    return out


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    return "object"


def schema_for_dataclass(cls: type) -> dict[str, Any]:
    """The object schema of a dataclass from its type hints."""
    hints = typing.get_type_hints(cls)
    properties: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        schema = schema_for_type(hints.get(f.name, Any))
        if schema is not None:
            properties[f.name] = schema
    return {"title": cls.__name__, "type": "object", "properties": properties}


def schema_for_value(value: Any) -> dict[str, Any] | None:
    """A schema from one JSON value, for dict channels whose shape is known only by example.
    Integers are typed as numbers (a later value may be a float); an empty array, a null or an
    array of arrays is left out of the schema."""
    kind = _json_type(value)
    if kind == "object":
        properties = {}
        for k, v in value.items():
            sub = schema_for_value(v)
            if sub is not None:
                properties[k] = sub
        return {"type": "object", "properties": properties}
    if kind == "array":
        return _array_of(schema_for_value(value[0])) if value else None
    if kind == "null":
        return None
    return {"type": "number" if kind == "integer" else kind}


# -- images -----------------------------------------------------------------------------------

try:  # the Pi extra: libjpeg-turbo straight from numpy, faster than OpenCV's encoder there
    import simplejpeg as _simplejpeg  # type: ignore[import-not-found]
except ImportError:
    _simplejpeg = None


def encode_jpeg(bgr: np.ndarray, quality: int) -> bytes:
    """JPEG of a (H, W, 3) BGR image: simplejpeg if installed, else ``cv2.imencode``."""
    if _simplejpeg is not None:
        return bytes(_simplejpeg.encode_jpeg(np.ascontiguousarray(bgr), quality=quality, colorspace="BGR"))
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"cv2.imencode could not encode a {bgr.shape} image as JPEG")
    return buf.tobytes()


def encode_png(mask: np.ndarray) -> bytes:
    """1-bit PNG of a pixel mask (bool or uint8; anything non-zero is set): a few hundred
    bytes and ~0.15 ms for 320x240, against ~0.5 ms for an 8-bit one."""
    binary = cv2.compare(np.ascontiguousarray(mask.view(np.uint8) if mask.dtype == bool else mask), 0, cv2.CMP_GT)
    ok, buf = cv2.imencode(".png", binary, [cv2.IMWRITE_PNG_BILEVEL, 1, cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError(f"cv2.imencode could not encode a {mask.shape} mask as PNG")
    return buf.tobytes()


def decode_image(message: dict[str, Any], *, color: bool = True) -> np.ndarray:
    """The image of a decoded ``foxglove.CompressedImage`` message: (H, W, 3) BGR, or (H, W)
    when ``color`` is False."""
    raw = np.frombuffer(base64.b64decode(message["data"]), np.uint8)
    image = cv2.imdecode(raw, cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ValueError(f"cannot decode a {message.get('format')!r} image of {raw.size} bytes")
    return image


def _stamp(unix_ns: int) -> dict[str, int]:
    return {"sec": unix_ns // 1_000_000_000, "nsec": unix_ns % 1_000_000_000}


def _compressed_image(unix_ns: int, data: bytes, fmt: str, frame_id: str) -> dict[str, Any]:
    return {"timestamp": _stamp(unix_ns), "frame_id": frame_id, "data": base64.b64encode(data).decode("ascii"), "format": fmt}


# -- the encoder: one firmware value -> MCAP messages -----------------------------------------


@dataclass(frozen=True, slots=True)
class _Out:
    topic: str
    schema_name: str
    schema: dict[str, Any]
    body: dict[str, Any]


class _Encoder:
    """Turns ``(channel, t, value)`` into the messages to write (runs on the writer thread)."""

    def __init__(self, *, jpeg_quality: int, time_offset_s: float) -> None:
        self.jpeg_quality = jpeg_quality
        self.time_offset_s = time_offset_s
        self._dict_schemas: dict[str, dict[str, Any]] = {}
        self._class_schemas: dict[type, dict[str, Any]] = {}

    def unix_ns(self, t: float) -> int:
        return max(0, int(round((t + self.time_offset_s) * 1e9)))

    def _dataclass_schema(self, cls: type) -> dict[str, Any]:
        if cls not in self._class_schemas:
            self._class_schemas[cls] = schema_for_dataclass(cls)
        return self._class_schemas[cls]

    def encode(self, channel: str, t: float, value: Any, *, with_mask: bool = True) -> list[_Out]:
        topic = TOPICS.get(channel, f"/{channel}")
        ns = self.unix_ns(t)
        if isinstance(value, EncodedImage):
            body = _compressed_image(ns, value.data, value.format, value.frame_id)
            return [_Out(topic, "foxglove.CompressedImage", COMPRESSED_IMAGE_SCHEMA, body)]
        if channel == "frame":
            body = _compressed_image(ns, encode_jpeg(value.bgr, self.jpeg_quality), "jpeg", "camera")
            return [_Out(topic, "foxglove.CompressedImage", COMPRESSED_IMAGE_SCHEMA, body)]
        if channel == "log" and isinstance(value, dict):
            return [_Out(topic, "foxglove.Log", LOG_SCHEMA, _log_body(ns, value))]
        if channel == "obstacles" and hasattr(value, "mask") and hasattr(value, "changed"):
            schema = dict(self._dataclass_schema(type(value)))
            schema["properties"] = {
                **schema["properties"],
                "changed_blocks": {"type": "integer"},
                "mask_pixels": {"type": "integer"},
            }
            body = to_json(value)
            body["changed_blocks"] = int(np.count_nonzero(value.changed))
            body["mask_pixels"] = int(np.count_nonzero(value.mask))
            out = [_Out(topic, f"robot.{type(value).__name__}", schema, body)]
            if with_mask:
                mask = _compressed_image(ns, encode_png(value.mask), "png", "camera")
                out.append(_Out(MASK_TOPIC, "foxglove.CompressedImage", COMPRESSED_IMAGE_SCHEMA, mask))
            return out
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            return [_Out(topic, f"robot.{type(value).__name__}", self._dataclass_schema(type(value)), to_json(value))]
        body = to_json(value) if isinstance(value, dict) else {"value": to_json(value)}
        body.setdefault("t", to_json(t))
        schema = self._dict_schemas.get(channel)
        if schema is None:
            schema = {"title": f"robot.{channel}", **(schema_for_value(body) or {})}
            self._dict_schemas[channel] = schema
        return [_Out(topic, f"robot.{channel}", schema, body)]


def _log_body(unix_ns: int, value: dict[str, Any]) -> dict[str, Any]:
    level = value.get("level", 0)
    if isinstance(level, str):
        number = _LOG_LEVELS.get(level.upper(), 0)
    elif isinstance(level, int):  # a logging module level: 10 DEBUG ... 50 CRITICAL
        number = min(5, max(0, level // 10)) if level >= 10 else 0
    else:
        number = 0
    return {
        "timestamp": _stamp(unix_ns),
        "level": number,
        "message": str(value.get("message", "")),
        "name": str(value.get("name", "")),
        "file": str(value.get("file", "")),
        "line": max(0, int(value.get("line", 0) or 0)),
    }


# -- the recorder -----------------------------------------------------------------------------

_CLOSE = object()


def _compression() -> CompressionType:
    """zstd if the zstandard module is there, else lz4, else none."""
    try:
        import zstandard  # noqa: F401
    except ImportError:
        try:
            import lz4.frame  # noqa: F401
        except ImportError:
            return CompressionType.NONE
        return CompressionType.LZ4
    return CompressionType.ZSTD


def free_mb(path: str | Path) -> float:
    """Free space (MB, 1e6 bytes) on the file system holding ``path``."""
    return shutil.disk_usage(path).free / 1e6


class McapRecorder:
    """Records firmware channels into ``run_dir/recording-0000.mcap``, ``-0001`` ...

    ``frame_every``: record every n-th frame written on the ``frame`` channel (and every n-th
    obstacle mask); ``time_offset_s`` is added to loop time to give the Unix time of the MCAP
    log and publish times (default: wall clock minus ``time.monotonic()`` now, right for the
    robot, where loop time is monotonic time). ``blocking=True`` (offline tools only) makes
    ``write()`` wait for room in the queue instead of dropping.
    """

    def __init__(
        self,
        run_dir: str | Path,
        *,
        frame_every: int = 3,
        jpeg_quality: int = 80,
        flush_s: float = 1.0,
        max_file_mb: float = 64.0,
        min_free_mb: float = 200.0,
        time_offset_s: float | None = None,
        queue_size: int = 2048,
        max_queued_frames: int = 16,
        chunk_size: int = 512 * 1024,
        metadata: dict[str, str] | None = None,
        blocking: bool = False,
        batch_s: float = 0.05,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if frame_every < 1:
            raise ValueError(f"frame_every must be >= 1; got {frame_every}")
        if flush_s <= 0:
            raise ValueError(f"flush_s must be > 0; got {flush_s}")
        self.run_dir = Path(run_dir)
        self.frame_every = frame_every
        self.flush_s = flush_s
        self.max_file_bytes = int(max_file_mb * 1e6)
        self.min_free_mb = min_free_mb
        self.time_offset_s = time.time() - time.monotonic() if time_offset_s is None else float(time_offset_s)
        self.chunk_size = chunk_size
        self.metadata = dict(metadata or {})
        self.blocking = blocking
        #: the writer thread takes what is queued, then sleeps this long (blocking: not at all)
        self.batch_s = batch_s
        self._clock = clock
        self._encoder = _Encoder(jpeg_quality=jpeg_quality, time_offset_s=self.time_offset_s)
        self._compression = _compression()
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
        self._frame_slots = threading.BoundedSemaphore(max_queued_frames)
        self._frames_seen = 0
        self._masks_seen = 0
        self._closing = False
        self._closed = False
        #: why recording stopped (disk full, free space floor, a fault), or ``None`` while it runs
        self.recording_stopped: str | None = None
        #: values dropped because the queue was full, per channel
        self.dropped: Counter[str] = Counter()
        #: values that could not be encoded, per channel
        self.encode_errors: Counter[str] = Counter()
        self.messages_written = 0
        #: bytes in the files so far (updated by the writer thread)
        self.bytes_written = 0
        #: the files written so far, in order
        self.files: list[Path] = []
        self._file: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._unflushed = 0
        self._bytes_closed = 0
        self._thread = threading.Thread(target=self._run, name="mcap-recorder", daemon=True)
        self._thread.start()

    @classmethod
    def from_config(cls, run_dir: str | Path, service: Any, **kwargs: Any) -> McapRecorder:
        """A recorder with the ``[service]`` settings (``robot.config.ServiceConfig``)."""
        settings = {
            "frame_every": service.frame_every,
            "jpeg_quality": service.jpeg_quality,
            "flush_s": service.flush_s,
            "max_file_mb": service.max_file_mb,
            "min_free_mb": service.min_free_mb,
        }
        settings.update(kwargs)
        return cls(run_dir, **settings)

    # -- the loop thread's side ---------------------------------------------------------------
    def write(self, channel: str, t: float, value: Any) -> None:
        """Queue ``value`` for recording; never blocks (unless ``blocking``), never raises."""
        if self.recording_stopped is not None or self._closing:
            return
        frame = channel == "frame"
        if frame:
            self._frames_seen += 1
            if (self._frames_seen - 1) % self.frame_every:
                return
            if not self._frame_slots.acquire(blocking=self.blocking):
                self.dropped[channel] += 1
                return
        elif channel == "obstacles":
            self._masks_seen += 1
            if (self._masks_seen - 1) % self.frame_every:
                value = _NoMask(value)
        try:
            self._queue.put((channel, t, value), block=self.blocking)
        except queue.Full:
            self.dropped[channel] += 1
            if frame:
                self._frame_slots.release()

    def close(self) -> None:
        """Write what is queued, finish the file (its summary and footer) and stop the thread."""
        if self._closed:
            return
        self._closing = True
        while self._thread.is_alive():
            try:
                self._queue.put(_CLOSE, timeout=0.5)
                break
            except queue.Full:
                continue
        self._thread.join()
        self._closed = True

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def status(self) -> dict[str, Any]:
        """What the service's status shows about the recording."""
        return {
            "recording": self.recording_stopped is None and not self._closed,
            "recording_stopped": self.recording_stopped,
            "files": [str(p) for p in self.files],
            "messages": self.messages_written,
            "bytes": self.bytes_written,
            "dropped": dict(self.dropped),
            "encode_errors": dict(self.encode_errors),
        }

    # -- the writer thread --------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._start_file()
            next_flush = self._clock() + self.flush_s
            closing = False
            while not closing:
                try:
                    item = self._queue.get(timeout=max(0.0, next_flush - self._clock()))
                except queue.Empty:
                    item = None
                # work in batches: one wake-up (and one hand-over of the GIL) per batch, not
                # per value, costs the loop thread less
                while item is not None:
                    if item is _CLOSE:
                        closing = True
                        break
                    self._handle(*item)
                    try:
                        item = self._queue.get_nowait()
                    except queue.Empty:
                        item = None
                if self._clock() >= next_flush:
                    self._flush()
                    next_flush = self._clock() + self.flush_s
                if not closing and not self.blocking:
                    time.sleep(min(self.batch_s, max(0.0, next_flush - self._clock())))
        except Exception as exc:  # the recorder's own fault must never reach the robot
            log.exception("recording stopped by a fault")
            self._stop(f"recorder fault: {type(exc).__name__}: {exc}")
        finally:
            self._finish_file()

    def _handle(self, channel: str, t: float, value: Any) -> None:
        if channel == "frame":
            self._frame_slots.release()
        if self._writer is None:
            return  # stopped: drain the queue
        with_mask = True
        if isinstance(value, _NoMask):
            value, with_mask = value.value, False
        try:
            outs = self._encoder.encode(channel, t, value, with_mask=with_mask)
            payloads = [(o, json.dumps(o.body, separators=(",", ":"), allow_nan=False).encode()) for o in outs]
        except (TypeError, ValueError, AttributeError, cv2.error) as exc:
            if not self.encode_errors[channel]:
                log.warning("recording: cannot encode a %s on channel %r: %s", type(value).__name__, channel, exc)
            self.encode_errors[channel] += 1
            return
        ns = self._encoder.unix_ns(t)
        try:
            for out, data in payloads:
                channel_id = self._channel_id(out)
                self._writer.add_message(channel_id, log_time=ns, publish_time=ns, data=data)
                self.messages_written += 1
                self._unflushed += 1
            if self._file is not None:
                size = self._file.tell()
                self.bytes_written = self._bytes_closed + size
                if size >= self.max_file_bytes:
                    self._finish_file()
                    self._start_file()
        except OSError as exc:
            self._disk_error(exc)

    def _channel_id(self, out: _Out) -> int:
        assert self._writer is not None
        key = (out.topic, out.schema_name)
        if key not in self._channels:
            schema_key = json.dumps(out.schema, sort_keys=True)
            if schema_key not in self._schemas:
                self._schemas[schema_key] = self._writer.register_schema(
                    name=out.schema_name, encoding=SchemaEncoding.JSONSchema, data=schema_key.encode()
                )
            self._channels[key] = self._writer.register_channel(
                topic=out.topic, message_encoding=MessageEncoding.JSON, schema_id=self._schemas[schema_key]
            )
        return self._channels[key]

    def _start_file(self) -> None:
        if self.recording_stopped is not None:
            return
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            if self._below_free_floor():
                return
            path = self.run_dir / FILE_PATTERN.format(index=len(self.files))
            self._file = open(path, "wb")  # closed in _finish_file or _abandon_file
            self.files.append(path)
            self._writer = Writer(self._file, chunk_size=self.chunk_size, compression=self._compression)
            self._channels.clear()
            self._schemas.clear()
            self._writer.start(profile="", library=LIBRARY)
            self._writer.add_metadata(
                METADATA_NAME,
                {
                    "time_offset_s": repr(self.time_offset_s),
                    "frame_every": str(self.frame_every),
                    "file_index": str(len(self.files) - 1),
                    "created_unix_s": f"{time.time():.3f}",
                    **{str(k): str(v) for k, v in self.metadata.items()},
                },
            )
            self._file.flush()  # a file on disk starts with the magic and header at once
            self._unflushed = 1
        except OSError as exc:
            self._disk_error(exc)

    def _flush(self) -> None:
        if self._writer is None or self._file is None:
            return
        if self._unflushed:
            try:
                self._writer.flush()
                os.fsync(self._file.fileno())
            except OSError as exc:
                self._disk_error(exc)
                return
            self._unflushed = 0
        if self._below_free_floor():
            self._finish_file()

    def _below_free_floor(self) -> bool:
        if self.min_free_mb <= 0:
            return False
        try:
            free = free_mb(self.run_dir)
        except OSError as exc:
            self._stop(f"cannot check the free space on {self.run_dir}: {exc}")
            return True
        if free < self.min_free_mb:
            self._stop(
                f"free space on {self.run_dir} is {free:.0f} MB, below [service] min_free_mb = {self.min_free_mb:g} MB"
            )
            return True
        return False

    def _disk_error(self, exc: OSError) -> None:
        where = self.files[-1] if self.files else self.run_dir
        if exc.errno == errno.ENOSPC:
            self._stop(f"disk full (ENOSPC) writing {where}")
        else:
            self._stop(f"cannot write {where}: {exc}")
        self._abandon_file()

    def _stop(self, reason: str) -> None:
        if self.recording_stopped is None:
            self.recording_stopped = reason
            log.warning("recording stopped (the robot keeps going): %s", reason)

    def _finish_file(self) -> None:
        """Finish the open file cleanly: last chunk, summary, footer, fsync, close."""
        writer, file = self._writer, self._file
        if writer is None or file is None:
            return
        try:
            writer.finish()
            file.flush()
            os.fsync(file.fileno())
        except OSError as exc:
            self._disk_error(exc)
            return
        self._bytes_closed += file.tell()
        self.bytes_written = self._bytes_closed
        file.close()
        self._writer = self._file = None

    def _abandon_file(self) -> None:
        """After a write error: close what can be closed; the file stays readable up to its
        last complete chunk."""
        file = self._file
        self._writer = self._file = None
        if file is None:
            return
        try:
            self._bytes_closed += file.tell()
            file.close()
        except OSError:
            # the buffered tail could not be written either; drop it with the handle
            try:
                os.close(file.fileno())
            except OSError:
                pass


@dataclass(frozen=True, slots=True)
class _NoMask:
    """An ``obstacles`` value whose mask is not recorded (not an n-th one)."""

    value: Any


class RecorderLogHandler(logging.Handler):
    """A logging handler that records log lines on the ``log`` channel (``/log``).

    ``now`` gives loop time (``time.monotonic`` on the robot)."""

    def __init__(self, recorder: Any, now: Callable[[], float] = time.monotonic, level: int = logging.INFO) -> None:
        super().__init__(level)
        self.recorder = recorder
        self.now = now

    def emit(self, record: logging.LogRecord) -> None:
        try:
            message = record.getMessage()
        except (TypeError, ValueError):
            message = str(record.msg)
        self.recorder.write(
            "log",
            self.now(),
            {"level": record.levelno, "name": record.name, "message": message, "file": record.pathname, "line": record.lineno},
        )


# -- retention --------------------------------------------------------------------------------


def _is_run_folder(path: Path) -> bool:
    """A run folder holds a recording or a run summary at its top level; nothing else is ever
    deleted by :func:`prune_runs`."""
    return path.is_dir() and not path.is_symlink() and (any(path.glob("*.mcap")) or (path / "summary.json").is_file())


def _folder_bytes(path: Path) -> int:
    total = 0
    for p in path.rglob("*"):
        try:
            if p.is_file() and not p.is_symlink():
                total += p.stat().st_size
        except OSError:
            continue
    return total


def prune_runs(runs_dir: str | Path, keep_runs: int, keep_mb: float, *, current: str | Path | None = None) -> list[Path]:
    """Delete the oldest run folders under ``runs_dir`` until at most ``keep_runs`` remain and
    they hold at most ``keep_mb`` MB; never ``current``. Returns the deleted folders.

    Age is the folder's modification time (its name breaks ties). Only folders that look like
    run folders (a ``*.mcap`` file or ``summary.json`` inside) count or are ever deleted."""
    root = Path(runs_dir)
    if not root.is_dir():
        return []
    keep_current = Path(current).resolve() if current is not None else None
    runs = []
    for p in root.iterdir():
        # the current run counts even before its first file is written
        is_current = keep_current is not None and p.is_dir() and p.resolve() == keep_current
        if not (is_current or _is_run_folder(p)):
            continue
        try:
            runs.append((p.stat().st_mtime, p.name, p, _folder_bytes(p)))
        except OSError:
            continue
    runs.sort()
    total = sum(r[3] for r in runs)
    count = len(runs)
    deleted: list[Path] = []
    for _mtime, _name, path, size in runs:
        if count <= keep_runs and total <= keep_mb * 1e6:
            break
        if keep_current is not None and path.resolve() == keep_current:
            continue
        try:
            shutil.rmtree(path)
        except OSError as exc:
            log.warning("retention: cannot delete %s: %s", path, exc)
            continue
        deleted.append(path)
        count -= 1
        total -= size
    return deleted


# -- reading ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    """One message read back: ``value`` is the decoded JSON (a dict) for JSON channels, the
    raw bytes otherwise."""

    topic: str
    log_time_ns: int
    schema: str
    value: Any

    @property
    def unix_s(self) -> float:
        return self.log_time_ns / 1e9


@dataclass
class FileReport:
    """How much of one file was read."""

    path: Path
    size: int
    #: bytes up to the end of the last complete record read (a chunk, with its messages)
    bytes_read: int = 0
    messages: int = 0
    #: the file ended with its footer (it was closed cleanly)
    complete: bool = False
    #: why reading stopped early (truncated, corrupt), or ``None``
    problem: str | None = None
    metadata: dict[str, str] = field(default_factory=dict)
    #: messages read per topic (all topics, also those not asked for)
    topics: Counter[str] = field(default_factory=Counter)

    def describe(self) -> str:
        if self.complete:
            return f"{self.path.name}: complete, {self.messages} messages"
        return (
            f"{self.path.name}: {self.problem}; recovered {self.messages} messages "
            f"from the first {self.bytes_read} of {self.size} bytes"
        )


class _CountingReader:
    """A read-only file wrapper that counts the bytes read (the streaming reader's position)
    and makes any short read the end of the file (mcap's reader would parse a cut field)."""

    def __init__(self, raw: IO[bytes]) -> None:
        self.raw = raw
        self.count = 0

    def read(self, n: int = -1) -> bytes:
        data = self.raw.read(n)
        self.count += len(data)
        if 0 <= len(data) < n:
            # a file returns less than asked only at its end: the record there is cut short
            raise EndOfFile()
        return data


def recording_files(path: str | Path) -> list[Path]:
    """The MCAP files of ``path`` (one file, or a run folder's ``*.mcap`` in name order);
    :class:`UsageError` if there are none or ``path`` does not exist."""
    p = Path(path)
    if p.is_dir():
        files = sorted(f for f in p.glob("*.mcap") if f.is_file())
        if not files:
            raise UsageError(f"{p}: no .mcap recording in this folder")
        return files
    if not p.exists():
        raise UsageError(f"{p}: no such recording (a .mcap file or a run folder)")
    if not p.is_file():
        raise UsageError(f"{p}: not a file or a folder")
    return [p]


def is_mcap(path: str | Path) -> bool:
    """True if ``path`` starts with the MCAP magic."""
    try:
        with open(path, "rb") as f:
            return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


class Recording:
    """The messages of a recording (one file or a run folder), read in file order.

    Iterating reads the files once, each up to its last complete chunk; afterwards
    :attr:`reports` says per file what was recovered. A file that is not MCAP at all, or
    cannot be opened, raises :class:`UsageError` naming it (before anything is read, for the
    first file)."""

    def __init__(self, path: str | Path, *, topics: Iterable[str] | None = None) -> None:
        self.path = Path(path)
        self.files = recording_files(path)
        self.topics = set(topics) if topics is not None else None
        self.reports: list[FileReport] = []
        #: files of a run folder cut before even the magic was on disk (read as empty)
        self._stubs: set[Path] = set()
        for f in self.files:
            if len(self.files) > 1 or self.path.is_dir():
                head = _head(f)
                if len(head) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(head):
                    self._stubs.add(f)
                    continue
            _check_mcap(f)

    def __iter__(self) -> Iterator[RecordedMessage]:
        self.reports = []
        for path in self.files:
            report = FileReport(path, path.stat().st_size)
            self.reports.append(report)
            if path in self._stubs:
                report.problem = "cut before its header was written"
                continue
            yield from _read_file(path, report, self.topics)

    @property
    def truncated(self) -> bool:
        return any(not r.complete for r in self.reports)

    @property
    def topic_counts(self) -> Counter[str]:
        """Messages per topic over all files (after iterating)."""
        total: Counter[str] = Counter()
        for r in self.reports:
            total.update(r.topics)
        return total

    @property
    def metadata(self) -> dict[str, str]:
        """The first file's ``robot.recording`` metadata (after iterating)."""
        return self.reports[0].metadata if self.reports else {}

    def describe(self) -> str:
        """One line per file that was not complete, or a line saying all were."""
        problems = [r.describe() for r in self.reports if not r.complete]
        if problems:
            return "; ".join(problems)
        return f"{len(self.reports)} file(s) complete, {sum(r.messages for r in self.reports)} messages"


def read_recording(path: str | Path, *, topics: Iterable[str] | None = None) -> Recording:
    """The messages of ``path`` (one ``.mcap`` file or a run folder), in file order, each file
    up to its last complete chunk: iterate the result, then its ``reports`` (and
    ``describe()``) say what was recovered. :class:`UsageError` naming the file for a path
    that is missing or not MCAP."""
    return Recording(path, topics=topics)


def _head(path: Path) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise UsageError(f"{path}: cannot read the recording: {exc.strerror or exc}") from None


def _check_mcap(path: Path) -> None:
    head = _head(path)
    if head != MCAP_MAGIC:
        if not head:
            what = "empty"
        elif MCAP_MAGIC.startswith(head):
            what = f"{len(head)} bytes, cut inside the MCAP magic"
        else:
            what = "no MCAP magic at the start"
        raise UsageError(f"{path}: not an MCAP recording ({what})")


def _decompression_errors() -> tuple[type[BaseException], ...]:
    errors: list[type[BaseException]] = [RuntimeError]  # lz4.frame's error
    try:
        import zstandard
    except ImportError:
        return tuple(errors)
    return (*errors, zstandard.ZstdError)


_DECOMPRESSION_ERRORS = _decompression_errors()


def _read_file(path: Path, report: FileReport, topics: set[str] | None) -> Iterator[RecordedMessage]:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as raw:
        counting = _CountingReader(raw)
        # no record can be longer than the file: a corrupt length is an error, not an allocation
        reader = StreamReader(counting, validate_crcs=True, record_size_limit=max(report.size, 1))  # type: ignore[arg-type]
        try:
            for record in reader.records:
                # the streaming reader hands out a chunk's records once the whole chunk is read
                report.bytes_read = counting.count
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Metadata):
                    if record.name == METADATA_NAME:
                        report.metadata = dict(record.metadata)
                elif isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    if channel is None:
                        raise McapError(f"message on channel {record.channel_id}, which no channel record declares")
                    report.messages += 1
                    report.topics[channel.topic] += 1
                    if topics is not None and channel.topic not in topics:
                        continue
                    schema = schemas.get(channel.schema_id)
                    data: Any = record.data
                    if channel.message_encoding == MessageEncoding.JSON:
                        data = json.loads(record.data)
                    yield RecordedMessage(channel.topic, record.log_time, schema.name if schema else "", data)
                elif isinstance(record, Footer):
                    report.complete = True
        except (EndOfFile, RecordLengthLimitExceeded):
            # a record that runs past the end of the file: the file was cut short
            report.problem = "truncated"
        except (InvalidMagic, McapError, ValueError, *_DECOMPRESSION_ERRORS) as exc:
            # CRCValidationError is a ValueError, and json.JSONDecodeError; a chunk that does not
            # decompress raises the codec's own error
            report.problem = f"corrupt at byte {counting.count} ({type(exc).__name__}: {exc})"
        if report.complete and report.problem is None:
            report.bytes_read = report.size


# -- demonstrations for behaviour cloning -----------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class Demonstration:
    """One frame and the command in force when it was taken.

    ``t`` is loop seconds (the recording's Unix time minus its ``time_offset_s``); ``source``
    is the arbiter level that produced the command ("operator" when an operator drove)."""

    t: float
    bgr: np.ndarray
    linear_m_s: float
    angular_rad_s: float
    source: str


def read_demonstrations(path: str | Path, *, sources: Iterable[str] | None = None) -> Iterator[Demonstration]:
    """Each recorded frame of ``path`` (file or run folder) with the latest ``/command`` at or
    before it. Frames before the first command are left out; ``sources`` keeps only commands
    from those arbiter levels (e.g. ``{"operator"}``).

    Commands and frames are each written in time order, and a command is written at its own
    time, before any frame taken later is written; so one pass with a short buffer of frames
    waiting for the next command pairs them exactly."""
    wanted = set(sources) if sources is not None else None
    recording = Recording(path, topics=(TOPICS["frame"], TOPICS["command"]))
    offset: float | None = None
    current: dict[str, Any] | None = None
    current_ns = -1
    pending: list[RecordedMessage] = []

    def emit(frame: RecordedMessage) -> Demonstration | None:
        if current is None or current_ns > frame.log_time_ns:
            return None
        if wanted is not None and current.get("source") not in wanted:
            return None
        return Demonstration(
            t=frame.unix_s - (offset or 0.0),
            bgr=decode_image(frame.value),
            linear_m_s=float(current["linear_m_s"]),
            angular_rad_s=float(current["angular_rad_s"]),
            source=str(current.get("source", "")),
        )

    for message in recording:
        if offset is None:
            offset = float(recording.metadata.get("time_offset_s", 0.0))
        if message.topic == TOPICS["frame"]:
            pending.append(message)
            continue
        # a command: frames taken before it were under the previous command
        while pending and pending[0].log_time_ns < message.log_time_ns:
            demo = emit(pending.pop(0))
            if demo is not None:
                yield demo
        current, current_ns = message.value, message.log_time_ns
    for frame in pending:
        demo = emit(frame)
        if demo is not None:
            yield demo
