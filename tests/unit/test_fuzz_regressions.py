"""What the mutation fuzzer (benchmarks/fuzz_readers.py) found, pinned; and a short run of the fuzzer itself.

Seed 0 of ``python -m benchmarks.fuzz_readers`` turned up two ways an OpenIGTLink stream crashed the
inbound bridge with a foreign exception instead of IgtlFormatError (which the operator counts and skips):
a version-2 message whose metadata names an unknown text encoding (pyigtl then does ``raise "..."``,
a TypeError; now checked before pyigtl sees it, and any other pyigtl exception is wrapped too), and a
TRANSFORM whose rotation part is a reflection or singular (scipy's ``Rotation.from_matrix`` raises
ValueError); and an IMAGE whose axes or centre hold NaN/inf (pyigtl warned computing its origin, and the
NaN spacing reached UsImageInfo).
"""

from __future__ import annotations

import argparse
import struct
import time

import numpy as np
import pyigtl
import pytest

from benchmarks import fuzz_readers
from operators.bridges.openigtlink import (
    IgtlFormatError,
    IgtlHeader,
    parse_header,
    parse_image,
    parse_transform,
    pose_message,
)


def split(packed: bytes) -> tuple[IgtlHeader, bytes]:
    return parse_header(packed[:58]), packed[58:]


def with_metadata_encoding(msg: pyigtl.MessageBase, encoding: int) -> bytes:
    """``msg`` packed as version 2 with one metadata entry whose value encoding is ``encoding``."""
    msg.header_version = 2
    msg.metadata = {"Probe": "L8-3"}
    packed = bytearray(msg.pack())
    _ext, meta_header_size, meta_size, _id = struct.unpack_from("> H H I I", packed, 58)
    meta_at = len(packed) - meta_header_size - meta_size
    packed[meta_at + 4 : meta_at + 6] = struct.pack("> H", encoding)  # index count, key size, then encoding
    return bytes(packed)


def test_image_metadata_in_an_unknown_encoding_is_our_error_naming_the_device() -> None:
    pixels = np.arange(4 * 5, dtype=np.uint8).reshape(1, 4, 5)
    head, body = split(with_metadata_encoding(pyigtl.ImageMessage(pixels, device_name="Image_Reference"), 9999))
    with pytest.raises(IgtlFormatError, match=r"IMAGE from 'Image_Reference': metadata entry 0 has text encoding 9999"):
        parse_image(head, body)


def test_transform_metadata_in_an_unknown_encoding_is_our_error_naming_the_device() -> None:
    head, body = split(with_metadata_encoding(pyigtl.TransformMessage(np.eye(4), device_name="Probe"), 7))
    with pytest.raises(IgtlFormatError, match=r"TRANSFORM from 'Probe': metadata entry 0 has text encoding 7"):
        parse_transform(head, body)


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_an_image_whose_axes_are_not_finite_is_refused_before_pyigtl_warns(value: float) -> None:
    head, body = split(pyigtl.ImageMessage(np.zeros((1, 4, 5), np.uint8), device_name="Image_Reference").pack())
    bad = bytearray(body)
    bad[12 + 4 * 3 : 12 + 4 * 4] = struct.pack("> f", value)  # the 4th of the 12 floats: the first of s
    with pytest.raises(IgtlFormatError, match=r"'Image_Reference': the axes, spacing or centre hold NaN or infinity"):
        parse_image(head, bad)


@pytest.mark.parametrize(("diagonal", "det"), [((1.0, 1.0, -1.0), "-1"), ((1.0, 1.0, 0.0), "0")])
def test_a_reflection_or_singular_transform_is_refused_with_its_determinant(
    diagonal: tuple[float, float, float], det: str
) -> None:
    matrix = np.eye(4)
    matrix[:3, :3] = np.diag(diagonal)
    head, body = split(pyigtl.TransformMessage(matrix, device_name="ProbeToReference").pack())
    with pytest.raises(IgtlFormatError, match=rf"not a rotation \(determinant {det}\)"):
        pose_message(parse_transform(head, body), stamp_ns=0, frame_id="patient")


def test_the_unmutated_seeds_read_cleanly() -> None:
    """The fuzzer's baseline: a finding is the mutation's doing, not a broken seed."""
    fuzz_readers.check_seeds()
    assert fuzz_readers.read_igtl(fuzz_readers.igtl_stream()[0], np.random.default_rng(0)) == 5


def test_the_same_seed_and_index_give_the_same_case() -> None:
    t = fuzz_readers.target("igtl")
    first = fuzz_readers.case_input(t, 3, 17)[1:]
    assert fuzz_readers.case_input(t, 3, 17)[1:] == first
    assert fuzz_readers.case_input(t, 4, 17)[1:] != first


@pytest.mark.slow
@pytest.mark.parametrize("name", fuzz_readers.TARGETS)
def test_two_seconds_of_fuzzing_find_nothing_foreign(name: str) -> None:
    """A forked child per target, memory capped, as the 60 s run does; only our errors may come out."""
    args = argparse.Namespace(seed=0, seconds=2.0, case_s=10.0, memory_mib=1024, out=None)
    tally = fuzz_readers.run_target(name, args)
    assert tally.cases > 10
    assert sum(tally.ours.values()) > 0 and tally.ok > 0  # the mutations both break and spare the input
    assert (tally.foreign, tally.hangs, tally.memory, tally.crashed) == (0, 0, 0, ""), tally.findings


def test_the_fuzzer_counts_a_hang_a_memory_blow_up_and_a_foreign_exception(monkeypatch: pytest.MonkeyPatch) -> None:
    """It is not blind: each kind of finding lands in its own column, with a reproducer line."""
    calls = iter(range(10**9))

    def run(data: bytes, rng: np.random.Generator) -> int:
        i = next(calls)
        if i == 0:
            time.sleep(30)  # the alarm interrupts it
        if i == 1:
            raise MemoryError
        if i == 2:
            raise KeyError("not ours")
        raise IgtlFormatError("ours")

    stream, sizes = fuzz_readers.igtl_stream()
    monkeypatch.setattr(fuzz_readers, "target", lambda name: fuzz_readers.Target(name, [stream], [sizes], run))
    tally = fuzz_readers.fuzz("igtl", seed=0, seconds=0.5, case_s=0.2, memory_mib=0, out=None)
    assert (tally.hangs, tally.memory, tally.foreign) == (1, 1, 1)
    assert tally.ours["IgtlFormatError"] == tally.cases - 3 and tally.ok == 0
    assert [line.split(": ", 1)[1] for line in tally.findings] == [
        "hang (no answer in 0.2 s)", "MemoryError (allocated past the address-space cap)", "KeyError: 'not ours'"]
    assert "--replay igtl:2" in tally.findings[2]
