"""Bad input, by property: decoders, the recording reader and the flow loader on hostile bytes and text.

Only our own error types may escape (MessageError, RecordingError, FlowError), each with a message
saying where; nothing may hang (every call runs under a SIGALRM deadline).  Derandomized so CI
sees the same examples every run.
"""

from __future__ import annotations

import re
import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sonoflow.errors import FlowError, MessageError, RecordingError
from sonoflow.flow import parse_flow
from sonoflow.mcapio import read_recording
from sonoflow.messages import (
    TYPESTORE,
    array_from_image,
    decode,
    encode,
    image_from_array,
    message_class,
    stamp_ns_from_cdr,
)

REPO = Path(__file__).resolve().parents[2]
REFERENCE = REPO / "recordings" / "reference-demo.mcap"
GOLDEN = REPO / "tests" / "flows" / "golden"
VALID_FLOWS = sorted(GOLDEN.glob("valid-*.yaml"))

MSGTYPES = sorted(
    {name for name in TYPESTORE.fielddefs if name.startswith("sonoflow_msgs/")}
    | {
        "sensor_msgs/msg/Image", "sensor_msgs/msg/JointState", "geometry_msgs/msg/PoseStamped",
        "geometry_msgs/msg/WrenchStamped", "rosgraph_msgs/msg/Clock", "std_msgs/msg/Header",
        "geometry_msgs/msg/Pose", "geometry_msgs/msg/Wrench", "geometry_msgs/msg/Vector3",
    }
)
"""Every type a flow can carry: all of ours plus the ROS 2 types the operators publish."""

SETTINGS = settings(
    max_examples=80, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)


@contextmanager
def deadline(seconds: float, what: str = "") -> Iterator[None]:
    """Fail instead of hanging: a decoder, reader or operator stuck in a loop trips the alarm."""

    def expired(signum: int, frame: Any) -> None:
        raise AssertionError(f"{what + ': ' if what else ''}no answer within {seconds} s: hangs on this input")

    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


# --------------------------------------------------------------------------- messages


_BASE_VALUES: dict[str, Callable[[], Any]] = {"string": lambda: "L3/L4", "bool": lambda: True}


def _value(kind: Any, spec: Any) -> Any:
    """A plausible value for one field of the typestore's field definitions."""
    kind = int(kind)
    if kind == 1:  # base type
        name = spec[0]
        if name in _BASE_VALUES:
            return _BASE_VALUES[name]()
        if name.startswith("float"):
            return 1.5
        return 3
    if kind == 2:  # nested message
        return sample_message(spec)
    (subkind, subspec), length = spec
    count = length if int(kind) == 3 and length else 3
    if int(subkind) == 1 and subspec[0] not in _BASE_VALUES:
        dtype = np.float64 if subspec[0] == "float64" else np.dtype(subspec[0].replace("byte", "uint8")
                                                                     .replace("char", "uint8"))
        return np.arange(count).astype(dtype)
    return [_value(subkind, subspec) for _ in range(count)]


def sample_message(msgtype: str) -> Any:
    fields = TYPESTORE.fielddefs[msgtype][1]
    return message_class(msgtype)(**{name: _value(kind, spec) for name, (kind, spec) in fields})


@cache
def sample_payload(msgtype: str) -> bytes:
    """A valid CDR payload of ``msgtype``, the seed the mutations start from."""
    payload = bytes(encode(sample_message(msgtype)))
    assert decode(payload, msgtype) is not None
    return payload


def test_every_sample_payload_round_trips() -> None:
    for msgtype in MSGTYPES:
        msg = decode(sample_payload(msgtype), msgtype)
        assert msg.__msgtype__ == msgtype and encode(msg).tobytes() == sample_payload(msgtype)


def _decode_or_our_error(payload: bytes, msgtype: str) -> None:
    with deadline(5.0):
        try:
            decode(payload, msgtype)
        except MessageError as exc:
            assert msgtype in str(exc) and f"{len(payload)} bytes" in str(exc)


@st.composite
def mutated_payload(draw: st.DrawFn, msgtype: str) -> bytes:
    """A valid payload truncated, bit-flipped, with a length field blown up, or extended."""
    data = bytearray(sample_payload(msgtype))
    how = draw(st.sampled_from(["truncate", "flip", "huge", "append"]))
    if how == "truncate":
        return bytes(data[: draw(st.integers(0, len(data) - 1))])
    if how == "append":
        return bytes(data) + draw(st.binary(min_size=1, max_size=64))
    if how == "huge":  # a 4-byte aligned word (CDR lengths are aligned u32) set to a huge count
        offset = draw(st.integers(4, max(4, len(data) - 4))) // 4 * 4
        data[offset:offset + 4] = draw(st.sampled_from([2**31 - 1, 2**32 - 1, 2**24])).to_bytes(4, "little")
        return bytes(data)
    for _ in range(draw(st.integers(1, 8))):
        bit = draw(st.integers(0, len(data) * 8 - 1))
        data[bit // 8] ^= 1 << (bit % 8)
    return bytes(data)


@pytest.mark.parametrize("msgtype", MSGTYPES)
def test_decoder_on_mutated_payloads_raises_only_message_error(msgtype: str) -> None:
    @SETTINGS
    @given(payload=mutated_payload(msgtype))
    def check(payload: bytes) -> None:
        _decode_or_our_error(payload, msgtype)

    check()


@pytest.mark.parametrize("msgtype", MSGTYPES)
def test_decoder_on_arbitrary_bytes_raises_only_message_error(msgtype: str) -> None:
    @settings(max_examples=50, deadline=None, derandomize=True)
    @given(body=st.binary(max_size=256), cdr_header=st.booleans())
    def check(body: bytes, cdr_header: bool) -> None:
        _decode_or_our_error((b"\x00\x01\x00\x00" if cdr_header else b"") + body, msgtype)

    check()


@SETTINGS
@given(payload=st.one_of(st.binary(max_size=128), st.just(b"")), image_bytes=st.binary(min_size=0, max_size=64))
def test_image_pixels_of_any_decoded_image_or_message_error(payload: bytes, image_bytes: bytes) -> None:
    """Garbage that decodes as an Image (sizes and encoding made up) must not reach numpy unchecked."""
    base = bytearray(encode(image_from_array(np.arange(12, dtype=np.uint8).reshape(3, 4), stamp_ns=5)))
    for i, b in enumerate(image_bytes):  # overwrite the header, sizes, encoding and pixels in turn
        base[(4 + i * 7) % len(base)] = b
    with deadline(5.0):
        for data in (bytes(base), b"\x00\x01\x00\x00" + payload):
            try:
                pixels = array_from_image(decode(data, "sensor_msgs/msg/Image"))
            except MessageError:
                continue
            assert pixels.ndim in (2, 3)


@SETTINGS
@given(payload=st.binary(max_size=64), msgtype=st.sampled_from(MSGTYPES))
def test_header_stamp_of_any_bytes_is_an_int_or_none(payload: bytes, msgtype: str) -> None:
    stamp = stamp_ns_from_cdr(payload, msgtype)
    assert stamp is None or isinstance(stamp, int)


# --------------------------------------------------------------------------- recordings


@cache
def reference_bytes() -> bytes:
    return REFERENCE.read_bytes()


def _read_or_our_error(path: Path) -> None:
    """Reading a hostile recording: a RecordingError naming the file, or a prefix that decodes."""
    with deadline(20.0):
        try:
            recording = read_recording(path)
            counted = sum(1 for _ in recording.messages())
        except RecordingError as exc:
            assert str(path) in str(exc) or path.name in str(exc), str(exc)
            return
    assert counted == recording.message_count  # the prefix it kept is what it streams


@settings(max_examples=100, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(
    how=st.sampled_from(["truncate", "flip", "huge"]),
    where=st.floats(0.0, 1.0, exclude_max=True),
    flips=st.integers(1, 16),
    seed=st.integers(0, 2**32 - 1),
)
def test_recording_reader_on_mutated_files_raises_only_recording_error(
    tmp_path: Path, how: str, where: float, flips: int, seed: int
) -> None:
    data = bytearray(reference_bytes())
    offset = int(where * len(data))
    if how == "truncate":
        data = data[:offset]
    elif how == "flip":
        rng = np.random.default_rng(seed)
        # near the chosen offset: headers, chunk lengths and the summary all get hit across examples
        for bit in rng.integers(offset * 8, min(len(data), offset + 4096) * 8, size=flips):
            data[bit // 8] ^= 1 << int(bit % 8)
    else:  # a huge declared size: an 8-byte little-endian word of all ones (MCAP lengths are u64)
        data[offset:offset + 8] = b"\xff" * 8
    path = tmp_path / "mutated.mcap"
    path.write_bytes(bytes(data))
    _read_or_our_error(path)


# --------------------------------------------------------------------------- flows

YAML_BITS = [*":-[]{}&*!|>'\"%@`#,? \t\nax0", "\x00", "é", "\ufeff", ".nan", "-.inf", "1e309", "-1", "0x", "~",
             "null", "true", "9" * 40, "!!python/object/apply:os.system", "<<: *a", "&a ", "*a", "- "]
"""YAML syntax, odd characters, special scalars, tags and anchors: what breaks a loader."""
LOCATED = re.compile(r"^<fuzzed>:\d+:\d+: \S")


@st.composite
def mutated_flow(draw: st.DrawFn) -> str:
    """A golden valid flow with characters replaced, inserted or deleted, or lines dropped or duplicated."""
    text = draw(st.sampled_from(VALID_FLOWS)).read_text()
    for _ in range(draw(st.integers(1, 4))):
        how = draw(st.sampled_from(["replace", "insert", "delete", "drop_line", "dup_line"]))
        if how in ("drop_line", "dup_line"):
            lines = text.splitlines(keepends=True)
            i = draw(st.integers(0, max(0, len(lines) - 1)))
            lines[i:i + 1] = [] if how == "drop_line" else [lines[i], lines[i]] if lines else []
            text = "".join(lines)
            continue
        i = draw(st.integers(0, len(text)))
        char = draw(st.sampled_from(YAML_BITS))
        if how == "replace":
            text = text[:i] + char + text[i + 1:]
        elif how == "insert":
            text = text[:i] + char + text[i:]
        else:
            text = text[:i] + text[i + 1:]
    return text


@settings(max_examples=200, deadline=None, derandomize=True)
@given(text=mutated_flow())
def test_flow_loader_on_mutated_yaml_raises_only_a_located_flow_error(text: str) -> None:
    with deadline(10.0):
        try:
            parse_flow(text, source="<fuzzed>")
        except FlowError as exc:
            first = str(exc).splitlines()[0] if str(exc) else ""
            assert LOCATED.match(first), f"not located: {str(exc)!r}"
