"""The serial motor protocol: frames, CRC, range checks and the streaming splitter."""

from __future__ import annotations

import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from drivers import motor_protocol as mp
from drivers.errors import MotorError, ProtocolError

seqs = st.integers(0, mp.SEQ_MAX)
permille = st.integers(-mp.PERMILLE_MAX, mp.PERMILLE_MAX)
messages = st.one_of(
    st.builds(mp.Drive, seqs, permille, permille),
    st.builds(mp.Stop, seqs),
    st.builds(mp.Heartbeat, seqs),
    st.builds(mp.Ack, seqs, permille, permille),
    st.builds(mp.ErrorReply, seqs, st.sampled_from(list(mp.ErrorCode))),
    st.builds(mp.WatchdogFired, seqs, st.integers(1, mp.TIMEOUT_MS_MAX)),
)
#: bytes that frames are made of, so random lines get past the first checks often
frame_bytes = st.binary(max_size=40) | st.text(alphabet="$*,-0123456789ACEFHMSWX\n", max_size=40).map(
    str.encode
)


def _outcome(line: bytes) -> mp.Message | ProtocolError:
    """What decoding ``line`` gives: the message, or the ProtocolError it raised."""
    try:
        return mp.decode(line)
    except ProtocolError as exc:
        return exc


# ----------------------------------------------------------------- CRC and layout


def test_crc8_is_crc8_smbus():
    # the check value of the CRC catalogue for CRC-8/SMBUS
    assert mp.crc8(b"123456789") == 0xF4
    assert mp.crc8(b"") == 0


def test_drive_frame_layout():
    frame = mp.encode_drive(123, 500, -500)
    assert frame == b"$M,123,500,-500*%02X\n" % mp.crc8(b"M,123,500,-500")
    assert frame == b"$M,123,500,-500*EC\n"  # the example in docs/serial-protocol.md
    assert len(frame) == 19


def test_longest_frame_fits_the_line_bound():
    longest = max(
        len(mp.encode_drive(mp.SEQ_MAX, -1000, -1000)),
        len(mp.encode_ack(mp.SEQ_MAX, -1000, -1000)),
        len(mp.encode_watchdog(mp.SEQ_MAX, mp.TIMEOUT_MS_MAX)),
        len(mp.encode_error(mp.SEQ_MAX, mp.ErrorCode.UNKNOWN_TYPE)),
    )
    assert longest == 24
    assert longest <= mp.MAX_LINE_BYTES


@pytest.mark.parametrize(
    ("frame", "expected"),
    [
        (mp.encode_stop(7), mp.Stop(7)),
        (mp.encode_heartbeat(65535), mp.Heartbeat(65535)),
        (mp.encode_ack(9, -1000, 1000), mp.Ack(9, -1000, 1000)),
        (mp.encode_error(3, mp.ErrorCode.OUT_OF_RANGE), mp.ErrorReply(3, mp.ErrorCode.OUT_OF_RANGE)),
        (mp.encode_watchdog(4, 250), mp.WatchdogFired(4, 250)),
    ],
)
def test_each_type_decodes(frame, expected):
    assert mp.decode(frame) == expected
    assert mp.decode(frame.rstrip(b"\n")) == expected


# ----------------------------------------------------------------- range checks, both ends


@pytest.mark.parametrize(
    ("build", "text"),
    [
        (lambda: mp.Drive(1, 1001, 0), "`left` must be an integer in [-1000, 1000]; got 1001"),
        (lambda: mp.Drive(1, 0, -1001), "`right` must be an integer in [-1000, 1000]; got -1001"),
        (lambda: mp.Stop(65536), "`seq` must be an integer in [0, 65535]; got 65536"),
        (lambda: mp.Drive(1, 0.5, 0), "`left` must be an integer in [-1000, 1000]; got 0.5"),
        (lambda: mp.WatchdogFired(1, 0), "`timeout_ms` must be an integer in [1, 10000]; got 0"),
    ],
)
def test_building_an_out_of_range_message_names_the_field(build, text):
    with pytest.raises(ProtocolError) as info:
        build()
    assert str(info.value) == text


def _framed(body: bytes) -> bytes:
    """A frame with a correct CRC around any body: what a confused sender could emit."""
    return b"$%s*%02X\n" % (body, mp.crc8(body))


@pytest.mark.parametrize(
    ("body", "code", "words"),
    [
        (b"M,5,2000,0", mp.ErrorCode.OUT_OF_RANGE, "`left` must be an integer in [-1000, 1000]; got 2000"),
        (b"M,70000,0,0", mp.ErrorCode.OUT_OF_RANGE, "`seq` must be an integer in [0, 65535]; got 70000"),
        (b"M,5,10", mp.ErrorCode.BAD_FIELD, "has 3 fields (seq, left, right); got 2"),
        (b"M,5,+10,0", mp.ErrorCode.BAD_FIELD, "`left` must be a decimal integer; got '+10'"),
        (b"M,5,010,0", mp.ErrorCode.BAD_FIELD, "`left` must be a decimal integer; got '010'"),
        (b"M,5,-0,0", mp.ErrorCode.BAD_FIELD, "got '-0'"),
        (b"X,5", mp.ErrorCode.UNKNOWN_TYPE, "`type` must be one of A, E, H, M, S, W; got 'X'"),
        (b"E,5,9", mp.ErrorCode.OUT_OF_RANGE, "`code` must be one of 1, 2, 3, 4; got 9"),
    ],
)
def test_decode_rejects_a_verified_but_bad_frame_with_its_code(body, code, words):
    line = _framed(body)
    with pytest.raises(mp.FrameError) as info:
        mp.decode(line)
    assert info.value.code is code
    assert words in str(info.value)
    assert repr(line) in str(info.value)


def test_decode_reports_the_seq_when_it_could_be_read():
    with pytest.raises(mp.FrameError) as info:
        mp.decode(_framed(b"M,42,0,5000"))
    assert info.value.seq == 42


@pytest.mark.parametrize(
    ("line", "words"),
    [
        (b"M,1,0,0*00\n", "must start with '$'"),
        (b"$M,1,0,0\n", "must end with '*' and two upper-case hex digits"),
        (b"$M,1,0,0*7b\n", "must end with '*' and two upper-case hex digits"),
        (b"$M,1,0,0*00\n", "CRC-8 is"),
        (b"$M,1," + b"0" * 40 + b"*00\n", "at most 32 allowed"),
    ],
)
def test_decode_rejects_unverifiable_frames_as_bad_checksum(line, words):
    with pytest.raises(mp.FrameError) as info:
        mp.decode(line)
    assert info.value.code is mp.ErrorCode.BAD_CHECKSUM
    assert words in str(info.value)


def test_the_errors_are_the_project_tree():
    with pytest.raises(MotorError):
        mp.decode(b"garbage")
    with pytest.raises(ValueError):
        mp.decode(b"garbage")


# ----------------------------------------------------------------- duty conversion


@pytest.mark.parametrize(
    ("duty", "permille"), [(0.0, 0), (1.0, 1000), (-1.0, -1000), (0.3334, 333), (-0.0005, 0), (0.0015, 2)]
)
def test_permille_from_duty_rounds_to_nearest(duty, permille):
    assert mp.permille_from_duty(duty) == permille


@pytest.mark.parametrize("duty", [1.0001, -2, float("nan"), float("inf"), True, "0.5"])
def test_permille_from_duty_rejects_bad_duty(duty):
    with pytest.raises(ProtocolError, match="`duty` must be a finite number in"):
        mp.permille_from_duty(duty)


@given(permille)
def test_duty_permille_round_trip(value):
    assert mp.permille_from_duty(mp.duty_from_permille(value)) == value


# ----------------------------------------------------------------- properties


@given(messages)
def test_decode_inverts_encode(message):
    frame = mp.encode(message)
    assert frame.startswith(b"$") and frame.endswith(b"\n")
    assert len(frame) <= mp.MAX_LINE_BYTES
    assert mp.decode(frame) == message


@given(messages, st.data())
def test_any_single_byte_corruption_is_rejected(message, data):
    frame = mp.encode(message)
    index = data.draw(st.integers(0, len(frame) - 1), label="index")
    byte = data.draw(st.integers(0, 255).filter(lambda b: b != frame[index]), label="byte")
    corrupted = frame[:index] + bytes([byte]) + frame[index + 1 :]
    with pytest.raises(ProtocolError):
        mp.decode(corrupted)


@given(messages, st.data())
def test_any_two_bit_error_inside_the_checked_body_is_rejected(message, data):
    frame = mp.encode(message)
    body_bits = range(8, (len(frame) - 4) * 8)  # between "$" and "*"
    first, second = data.draw(
        st.lists(st.sampled_from(body_bits), min_size=2, max_size=2, unique=True), label="bits"
    )
    corrupted = bytearray(frame)
    for bit in (first, second):
        corrupted[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(ProtocolError):
        mp.decode(bytes(corrupted))


@pytest.mark.parametrize(
    "frame",
    [
        mp.encode_drive(65535, -1000, -1000),
        mp.encode_ack(23456, -1000, -1000),
        mp.encode_drive(12345, -999, -1000),
        mp.encode_ack(65535, 999, -999),
    ],
)
def test_every_two_bit_error_in_the_longest_frames_is_rejected(frame):
    # bodies over 16 bytes are longer than the CRC polynomial's order (127 bits), so there
    # the CRC alone misses flips 127 bits apart; the field checks must catch those
    body_bits = range(8, (len(frame) - 4) * 8)
    accepted = []
    for first in body_bits:
        for second in range(first + 1, body_bits.stop):
            corrupted = bytearray(frame)
            corrupted[first // 8] ^= 1 << (first % 8)
            corrupted[second // 8] ^= 1 << (second % 8)
            if not isinstance(_outcome(bytes(corrupted)), ProtocolError):
                accepted.append(bytes(corrupted))
    assert accepted == []


@given(messages, st.data())
def test_a_truncated_frame_is_rejected(message, data):
    frame = mp.encode(message)
    cut = data.draw(st.integers(0, len(frame) - 2), label="cut")  # keeps less than the body
    with pytest.raises(ProtocolError):
        mp.decode(frame[:cut])


@given(frame_bytes)
@example(b"$*00")
@example(b"$M,1,0,0*")
@example(b"\xff\xfe$\x00*00")
def test_garbage_never_raises_anything_but_protocol_error(line):
    outcome = _outcome(line)
    if not isinstance(outcome, ProtocolError):
        # whatever does decode is canonical: it encodes back to the same bytes
        assert mp.encode(outcome) == line.rstrip(b"\n") + b"\n"


# ----------------------------------------------------------------- splitter


def test_splitter_cuts_lines_and_drops_leading_garbage():
    splitter = mp.LineSplitter()
    a, b = mp.encode_ack(1, 0, 0), mp.encode_ack(2, 5, 5)
    assert splitter.feed(b"noise" + a + b[:7]) == [a[:-1]]
    assert splitter.feed(b[7:]) == [b[:-1]]
    assert splitter.discarded_bytes == 5


def test_splitter_resyncs_on_dollar_inside_a_line():
    splitter = mp.LineSplitter()
    frame = mp.encode_stop(3)
    lines = splitter.feed(b"$M,1,10" + frame)
    assert lines == [frame[:-1]]
    assert mp.decode(lines[0]) == mp.Stop(3)
    assert splitter.discarded_bytes == len(b"$M,1,10")


def test_splitter_drops_overlong_lines_and_recovers():
    splitter = mp.LineSplitter(max_line_bytes=mp.MAX_LINE_BYTES)
    frame = mp.encode_heartbeat(9)
    lines = splitter.feed(b"$" + b"1" * 100 + b"\n" + frame)
    assert lines == [frame[:-1]]
    assert splitter.overlong_lines == 1
    # a line of exactly the bound is kept, one byte more is not
    exact = b"$" + b"A" * (mp.MAX_LINE_BYTES - 2)
    assert splitter.feed(exact + b"\n") == [exact]
    assert splitter.feed(b"$" + b"A" * (mp.MAX_LINE_BYTES - 1) + b"\n") == []
    assert splitter.overlong_lines == 2


def test_splitter_rejects_a_bad_bound():
    with pytest.raises(ProtocolError, match="`max_line_bytes` must be an integer >= 5; got 2"):
        mp.LineSplitter(max_line_bytes=2)


@given(st.binary(max_size=200), messages)
def test_splitter_recovers_the_frame_after_any_garbage(garbage, message):
    frame = mp.encode(message)
    splitter = mp.LineSplitter()
    lines = splitter.feed(garbage + frame)
    assert lines[-1] == frame[:-1]
    assert mp.decode(lines[-1]) == message


@given(st.binary(max_size=300), st.lists(st.integers(0, 300), max_size=10))
def test_splitter_output_is_bounded_and_independent_of_chunking(stream, cuts):
    whole = mp.LineSplitter()
    expected = whole.feed(stream)
    chunked = mp.LineSplitter()
    got = []
    start = 0
    for cut in sorted(cuts) + [len(stream)]:
        got += chunked.feed(stream[start:cut])
        start = max(start, cut)
    assert got == expected
    assert chunked.discarded_bytes == whole.discarded_bytes
    assert chunked.overlong_lines == whole.overlong_lines
    for line in got:
        assert line.startswith(b"$")
        assert b"\n" not in line and b"$" not in line[1:]
        assert len(line) + 1 <= mp.MAX_LINE_BYTES
        assert isinstance(_outcome(line), ProtocolError | mp.Message)
