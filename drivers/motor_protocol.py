"""The line protocol between the Pi and a small serial motor controller.

NMEA-style ASCII frames, one per line (specified in ``docs/serial-protocol.md``)::

    $<TYPE>,<seq>[,<field>...]*<CC>\\n

``CC`` is the CRC-8/SMBUS (poly 0x07, init 0x00, no reflection, no final XOR; check value
0xF4 for ``b"123456789"``) of the bytes strictly between ``$`` and ``*``, as two upper-case
hex digits. A CRC-8 instead of NMEA's XOR: it detects every error burst of up to 8 bits
(so every single-byte corruption) and every two-bit error in a frame of this length, where
the XOR misses two flips of the same bit; it costs a microcontroller a 256-byte table or an
8-step loop per byte.

Host to controller: ``M`` drive (left, right in per mille of full duty, -1000..1000),
``S`` stop, ``H`` heartbeat. Controller to host: ``A`` ack (seq, applied left, right),
``E`` error (seq, code), ``W`` watchdog fired (seq, timeout in ms). In controller frames
``seq`` is always the sequence number of the last host frame the controller accepted (0
before the first one). Host sequence numbers run 1..65535 and wrap to 1.

Everything here is pure: encode/decode functions and a streaming line splitter. Values are
range-checked when a message is built and when a frame is decoded, so both ends check.
"""

from __future__ import annotations

import enum
import math
import re
from dataclasses import dataclass

from drivers.errors import ProtocolError

#: sequence numbers are 0..SEQ_MAX in every frame (the host sends 1..SEQ_MAX)
SEQ_MAX = 65535
#: wheel values are integers in -PERMILLE_MAX..PERMILLE_MAX (per mille of full duty)
PERMILLE_MAX = 1000
#: the longest frame any end may send, ``$`` to ``\n`` inclusive (the longest legal
#: frame, ``$M,65535,-1000,-1000*CC\n``, is 24 bytes)
MAX_LINE_BYTES = 32
#: the controller's default heartbeat timeout
HEARTBEAT_TIMEOUT_S = 0.25
#: bounds of the ``timeout_ms`` field of a ``W`` frame
TIMEOUT_MS_MAX = 10_000

_START = 0x24  # "$"
_END = 0x2A  # "*"
_NEWLINE = 0x0A  # "\n"
_HEX_UPPER = frozenset(b"0123456789ABCDEF")
#: a canonical decimal integer: no sign on zero, no leading zeros, at most 5 digits
_INT_RE = re.compile(r"0|-?[1-9][0-9]{0,4}")


class ErrorCode(enum.IntEnum):
    """The code an ``E`` frame carries."""

    #: the frame could not be verified: no ``$`` or ``*``, the check is not two upper-case
    #: hex digits, the CRC does not match, or the line is too long
    BAD_CHECKSUM = 1
    #: a verified frame with the wrong number of fields or a field that is not an integer
    BAD_FIELD = 2
    #: a verified, well-formed frame with a value outside its range
    OUT_OF_RANGE = 3
    #: a verified frame whose type the receiver does not take
    UNKNOWN_TYPE = 4


class FrameError(ProtocolError):
    """A frame that cannot be encoded or decoded.

    ``code`` says which :class:`ErrorCode` a controller answers with; ``seq`` is the frame's
    sequence number when it could be read (else ``None``); ``line`` the offending bytes.
    """

    def __init__(
        self, message: str, *, code: ErrorCode, seq: int | None = None, line: bytes | None = None
    ) -> None:
        self.code = code
        self.seq = seq
        self.line = line
        where = f"motor frame {line!r}: " if line is not None else ""
        super().__init__(f"{where}{message}")


# --------------------------------------------------------------------------- CRC-8


def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _crc8_table()


def crc8(data: bytes) -> int:
    """CRC-8/SMBUS of ``data``: poly x^8 + x^2 + x + 1 (0x07), init 0, no reflection, no XOR-out."""
    crc = 0
    for byte in data:
        crc = _CRC8_TABLE[crc ^ byte]
    return crc


# --------------------------------------------------------------------------- messages


def _check_int(name: str, value: object, low: int, high: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool):
        raise FrameError(
            f"`{name}` must be an integer in [{low}, {high}]; got {value!r}", code=ErrorCode.BAD_FIELD
        )
    if not low <= value <= high:
        raise FrameError(
            f"`{name}` must be an integer in [{low}, {high}]; got {value!r}",
            code=ErrorCode.OUT_OF_RANGE,
        )


def _check_seq(seq: object) -> None:
    _check_int("seq", seq, 0, SEQ_MAX)


def _check_wheels(left: object, right: object) -> None:
    _check_int("left", left, -PERMILLE_MAX, PERMILLE_MAX)
    _check_int("right", right, -PERMILLE_MAX, PERMILLE_MAX)


@dataclass(frozen=True, slots=True)
class Drive:
    """``M``: drive the wheels at ``left``/``right`` per mille of full duty (sign is direction)."""

    seq: int
    left: int
    right: int

    def __post_init__(self) -> None:
        _check_seq(self.seq)
        _check_wheels(self.left, self.right)


@dataclass(frozen=True, slots=True)
class Stop:
    """``S``: both wheels to zero."""

    seq: int

    def __post_init__(self) -> None:
        _check_seq(self.seq)


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """``H``: feeds the controller's watchdog, changes nothing (every host frame does that too)."""

    seq: int

    def __post_init__(self) -> None:
        _check_seq(self.seq)


@dataclass(frozen=True, slots=True)
class Ack:
    """``A``: the controller accepted frame ``seq`` and now applies ``left``/``right``."""

    seq: int
    left: int
    right: int

    def __post_init__(self) -> None:
        _check_seq(self.seq)
        _check_wheels(self.left, self.right)


@dataclass(frozen=True, slots=True)
class ErrorReply:
    """``E``: the controller rejected the frame after ``seq`` (the last one it accepted)."""

    seq: int
    code: ErrorCode

    def __post_init__(self) -> None:
        _check_seq(self.seq)
        if not isinstance(self.code, ErrorCode):
            allowed = ", ".join(str(int(c)) for c in ErrorCode)
            raise FrameError(
                f"`code` must be one of {allowed}; got {self.code!r}", code=ErrorCode.OUT_OF_RANGE
            )


@dataclass(frozen=True, slots=True)
class WatchdogFired:
    """``W``: no valid frame for ``timeout_ms`` after frame ``seq``; the wheels were stopped."""

    seq: int
    timeout_ms: int

    def __post_init__(self) -> None:
        _check_seq(self.seq)
        _check_int("timeout_ms", self.timeout_ms, 1, TIMEOUT_MS_MAX)


Message = Drive | Stop | Heartbeat | Ack | ErrorReply | WatchdogFired
#: what the host sends and the controller takes
HOST_MESSAGES = (Drive, Stop, Heartbeat)
#: what the controller sends and the host takes
CONTROLLER_MESSAGES = (Ack, ErrorReply, WatchdogFired)

_TYPE_OF: dict[type, str] = {
    Drive: "M",
    Stop: "S",
    Heartbeat: "H",
    Ack: "A",
    ErrorReply: "E",
    WatchdogFired: "W",
}
_CLASS_OF = {letter: cls for cls, letter in _TYPE_OF.items()}
#: the fields after ``seq`` for each type
_FIELDS: dict[str, tuple[str, ...]] = {
    "M": ("left", "right"),
    "S": (),
    "H": (),
    "A": ("left", "right"),
    "E": ("code",),
    "W": ("timeout_ms",),
}


def _fields_of(message: Message) -> tuple[int, ...]:
    if isinstance(message, Drive | Ack):
        return (message.seq, message.left, message.right)
    if isinstance(message, ErrorReply):
        return (message.seq, int(message.code))
    if isinstance(message, WatchdogFired):
        return (message.seq, message.timeout_ms)
    return (message.seq,)


# --------------------------------------------------------------------------- encode


def encode(message: Message) -> bytes:
    """The frame for ``message``, ``$`` to ``\\n`` inclusive."""
    try:
        letter = _TYPE_OF[type(message)]
    except KeyError:
        allowed = ", ".join(sorted(cls.__name__ for cls in _TYPE_OF))
        raise FrameError(
            f"`message` must be one of {allowed}; got {message!r}", code=ErrorCode.UNKNOWN_TYPE
        ) from None
    body = ",".join([letter, *(str(v) for v in _fields_of(message))]).encode("ascii")
    return b"$%s*%02X\n" % (body, crc8(body))


def encode_drive(seq: int, left: int, right: int) -> bytes:
    """An ``M`` frame; ``left``/``right`` in per mille of full duty, -1000..1000."""
    return encode(Drive(seq, left, right))


def encode_stop(seq: int) -> bytes:
    """An ``S`` frame."""
    return encode(Stop(seq))


def encode_heartbeat(seq: int) -> bytes:
    """An ``H`` frame."""
    return encode(Heartbeat(seq))


def encode_ack(seq: int, left: int, right: int) -> bytes:
    """An ``A`` frame echoing ``seq`` and the values now applied."""
    return encode(Ack(seq, left, right))


def encode_error(seq: int, code: ErrorCode) -> bytes:
    """An ``E`` frame; ``seq`` is the last frame the controller accepted."""
    return encode(ErrorReply(seq, ErrorCode(code)))


def encode_watchdog(seq: int, timeout_ms: int) -> bytes:
    """A ``W`` frame; ``seq`` is the last frame before the silence."""
    return encode(WatchdogFired(seq, timeout_ms))


# --------------------------------------------------------------------------- decode


def _parse_int(name: str, text: str, line: bytes, seq: int | None) -> int:
    if not _INT_RE.fullmatch(text):
        raise FrameError(
            f"`{name}` must be a decimal integer; got {text!r}",
            code=ErrorCode.BAD_FIELD,
            seq=seq,
            line=line,
        )
    return int(text)


def decode(line: bytes) -> Message:
    """The message in one frame (with or without its ``\\n``).

    Raises :class:`FrameError` (a :class:`~drivers.errors.ProtocolError`) naming what is
    wrong, with the :class:`ErrorCode` a controller answers: framing and CRC first, then
    the type, the fields, and the ranges.
    """
    if not isinstance(line, bytes | bytearray | memoryview):
        raise FrameError(f"`line` must be bytes; got {type(line).__name__}", code=ErrorCode.BAD_FIELD)
    line = bytes(line)
    raw = line[:-1] if line.endswith(b"\n") else line
    if len(raw) + 1 > MAX_LINE_BYTES:
        raise FrameError(
            f"frame is {len(raw) + 1} bytes; at most {MAX_LINE_BYTES} allowed",
            code=ErrorCode.BAD_CHECKSUM,
            line=line,
        )
    if len(raw) < 4 or raw[0] != _START:
        raise FrameError("frame must start with '$'", code=ErrorCode.BAD_CHECKSUM, line=line)
    if raw[-3] != _END or not _HEX_UPPER.issuperset(raw[-2:]):
        raise FrameError(
            "frame must end with '*' and two upper-case hex digits",
            code=ErrorCode.BAD_CHECKSUM,
            line=line,
        )
    body = raw[1:-3]
    sent = int(raw[-2:], 16)
    computed = crc8(body)
    if sent != computed:
        raise FrameError(
            f"CRC-8 is {computed:02X} but the frame says {sent:02X}",
            code=ErrorCode.BAD_CHECKSUM,
            line=line,
        )
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise FrameError("frame must be ASCII", code=ErrorCode.BAD_FIELD, line=line) from None
    parts = text.split(",")
    letter = parts[0]
    if letter not in _CLASS_OF:
        allowed = ", ".join(sorted(_CLASS_OF))
        raise FrameError(
            f"`type` must be one of {allowed}; got {letter!r}", code=ErrorCode.UNKNOWN_TYPE, line=line
        )
    names = ("seq", *_FIELDS[letter])
    if len(parts) - 1 != len(names):
        raise FrameError(
            f"a {letter!r} frame has {len(names)} fields ({', '.join(names)}); got {len(parts) - 1}",
            code=ErrorCode.BAD_FIELD,
            line=line,
        )
    seq = _parse_int("seq", parts[1], line, None)
    values = [seq]
    values += [_parse_int(n, p, line, seq) for n, p in zip(names[1:], parts[2:], strict=True)]
    try:
        if letter == "E":
            code = values[1]
            if code not in ErrorCode._value2member_map_:
                allowed = ", ".join(str(int(c)) for c in ErrorCode)
                raise FrameError(
                    f"`code` must be one of {allowed}; got {code}", code=ErrorCode.OUT_OF_RANGE
                )
            return ErrorReply(seq, ErrorCode(code))
        return _CLASS_OF[letter](*values)
    except FrameError as exc:
        # re-raise with the line and the sequence number attached
        message = str(exc)
        raise FrameError(message, code=exc.code, seq=seq, line=line) from None


# --------------------------------------------------------------------------- values


def permille_from_duty(duty: float) -> int:
    """Normalised duty in [-1, 1] to the protocol's integer per mille (rounded to nearest)."""
    if isinstance(duty, bool) or not isinstance(duty, int | float) or not math.isfinite(duty):
        raise ProtocolError(f"`duty` must be a finite number in [-1, 1]; got {duty!r}")
    if not -1.0 <= duty <= 1.0:
        raise ProtocolError(f"`duty` must be a finite number in [-1, 1]; got {duty!r}")
    return round(duty * PERMILLE_MAX)


def duty_from_permille(permille: int) -> float:
    """The protocol's per mille back to a normalised duty in [-1, 1]."""
    _check_int("permille", permille, -PERMILLE_MAX, PERMILLE_MAX)
    return permille / PERMILLE_MAX


# --------------------------------------------------------------------------- splitter


class LineSplitter:
    """Cuts a byte stream into candidate frames, resyncing on ``$``.

    :meth:`feed` returns the complete lines seen so far, each starting with ``$`` and
    without its ``\\n``. Bytes before a ``$`` are garbage and dropped; a ``$`` inside a line
    starts a new line (the partial one is dropped); a line longer than ``max_line_bytes``
    (with its ``\\n``) is dropped whole and the splitter waits for the next ``$``. Memory is
    bounded by ``max_line_bytes``. Nothing here raises on bad input; :func:`decode` judges
    the lines.
    """

    def __init__(self, max_line_bytes: int = MAX_LINE_BYTES) -> None:
        if isinstance(max_line_bytes, bool) or not isinstance(max_line_bytes, int) or max_line_bytes < 5:
            raise ProtocolError(f"`max_line_bytes` must be an integer >= 5; got {max_line_bytes!r}")
        self.max_line_bytes = max_line_bytes
        #: bytes dropped as garbage (outside lines, partial and overlong lines)
        self.discarded_bytes = 0
        #: lines dropped because they grew past ``max_line_bytes``
        self.overlong_lines = 0
        self._line: bytearray | None = None

    def feed(self, data: bytes) -> list[bytes]:
        """Add ``data``; return the lines it completed."""
        lines: list[bytes] = []
        limit = self.max_line_bytes - 1  # without the "\n"
        view = bytes(data)
        i, n = 0, len(view)
        while i < n:
            if self._line is None:
                start = view.find(b"$", i)
                if start < 0:
                    self.discarded_bytes += n - i
                    break
                self.discarded_bytes += start - i
                self._line = bytearray(b"$")
                i = start + 1
                continue
            newline = view.find(b"\n", i)
            dollar = view.find(b"$", i)
            stops = [p for p in (newline, dollar) if p >= 0]
            stop = min(stops) if stops else n
            if len(self._line) + (stop - i) > limit:
                self.overlong_lines += 1
                self.discarded_bytes += len(self._line) + (stop - i)
                self._line = None
                i = stop
                if stop < n and view[stop] == _NEWLINE:
                    self.discarded_bytes += 1
                    i += 1
                continue
            self._line += view[i:stop]
            if stop == n:
                break
            if view[stop] == _NEWLINE:
                lines.append(bytes(self._line))
                self._line = None
                i = stop + 1
            else:  # a "$" inside a line: resync on it
                self.discarded_bytes += len(self._line)
                self._line = bytearray(b"$")
                i = stop + 1
        return lines

    def reset(self) -> None:
        """Drop any partial line."""
        if self._line is not None:
            self.discarded_bytes += len(self._line)
        self._line = None
