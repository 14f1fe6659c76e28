"""VideoCapture: the frame maths directly, then the operator on real video files and a real FIFO.

The videos are written here with cv2.VideoWriter in FFV1 (lossless, in opencv-python-headless), so
every received frame can be compared pixel for pixel with the frame that was written. Each frame also
carries its index as a bright bar at column BAR_X0 + 8 * index, so a failure says which frame came.
"""

from __future__ import annotations

import itertools
import os
import threading
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from operators.bridges.video import (
    Crop,
    VideoCapture,
    VideoDeviceError,
    check_crop,
    convert_frame,
    crop_frame,
    describe_device,
    device_kind,
    is_stalled,
    parse_device,
    passes_rate_gate,
    retry_delay_s,
)
from sonoflow.harness import run_source
from sonoflow.host import OperatorHost, SourceRunner
from sonoflow.messages import array_from_image, decode, encode, image_from_array, msgtype_of, stamp_ns_of

WIDTH, HEIGHT = 160, 120
BAR_X0, BAR_W = 12, 4
CROP = Crop(x=8, y=6, width=136, height=100)


def scene(index: int, *, colour: bool, width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """A BGR frame: a gradient (so a shifted crop shows) and a bar (value 255, above the gradient's
    maximum of 199) at column BAR_X0 + 8 * index. Grey scenes have B = G = R, so mono8 is exact."""
    yy, xx = np.mgrid[0:height, 0:width]
    if colour:
        frame = np.stack([(3 * xx + yy) % 200, (2 * yy) % 200, (xx + 5 * yy) % 200], axis=-1).astype(np.uint8)
        bar = (40, 160, 255)
    else:
        frame = np.repeat(((xx + 2 * yy) % 200).astype(np.uint8)[..., None], 3, axis=-1)
        bar = (255, 255, 255)
    x0 = BAR_X0 + 8 * index
    frame[:, x0 : x0 + BAR_W] = bar
    return frame


def write_video(path: Path, frames: list[np.ndarray], fps: float = 30.0) -> Path:
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), fps, (width, height))
    assert writer.isOpened(), "this OpenCV cannot write FFV1"
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


def pixels_of(msg: Any) -> np.ndarray:
    """mono8 through the shared helper; rgb8 by hand (array_from_image reads mono only)."""
    if msg.encoding == "rgb8":
        assert msg.step == msg.width * 3 and len(msg.data) == msg.height * msg.step
        return np.asarray(msg.data).reshape(msg.height, msg.width, 3)
    return array_from_image(msg)


def bar_index(pixels: np.ndarray, crop_x: int) -> int:
    """The frame index a received image carries: where its bar (255 in every row) starts."""
    red = pixels if pixels.ndim == 2 else pixels[..., 0]
    columns = np.flatnonzero((red == 255).all(axis=0))
    assert len(columns) == BAR_W, f"bar of {len(columns)} columns"
    return int((columns[0] + crop_x - BAR_X0) // 8)


def images(out: list[tuple[str, Any]]) -> list[Any]:
    return [msg for port, msg in out if port == "image"]


def states(out: list[tuple[str, Any]]) -> list[str]:
    return [msg.state for port, msg in out if port == "status"]


# --------------------------------------------------------------------------------------------------
# Pure functions.


def test_a_string_of_digits_is_a_device_index_and_kinds_follow_the_name(tmp_path: Path) -> None:
    assert parse_device("0") == 0 and parse_device(" 3 ") == 3 and parse_device(2) == 2
    assert parse_device("/dev/video0") == "/dev/video0"
    assert device_kind(0) == "index"
    assert device_kind("/dev/video7") == "device"
    assert device_kind("rtsp://10.0.0.5/stream") == "url"
    assert device_kind(str(tmp_path / "sweep.avi")) == "file"
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    assert device_kind(str(fifo)) == "device"  # exists, not a regular file: a live device
    assert describe_device(1) == "video device 1 (/dev/video1)"
    assert describe_device("/dev/video7") == "video device '/dev/video7'"
    assert describe_device("a.avi") == "video file 'a.avi'"


def test_crop_check_names_the_device_and_both_sizes() -> None:
    check_crop(Crop(x=0, y=0, width=800, height=600), 800, 600, 0)  # the whole frame fits
    check_crop(None, 10, 10, 0)
    with pytest.raises(VideoDeviceError) as err:
        check_crop(Crop(x=100, y=50, width=720, height=500), 800, 600, "/dev/video2")
    text = str(err.value)
    assert "width: 720, height: 500" in text and "800x600" in text and "'/dev/video2'" in text
    assert "reaching x=820" in text
    with pytest.raises(VideoDeviceError, match="reaching x=800, y=601"):
        check_crop(Crop(x=0, y=1, width=800, height=600), 800, 600, 0)


def test_crop_takes_rows_y_and_columns_x() -> None:
    frame = np.arange(12 * 10 * 3, dtype=np.uint8).reshape(12, 10, 3)
    region = crop_frame(frame, Crop(x=2, y=3, width=4, height=5))
    assert region.shape == (5, 4, 3)
    assert np.array_equal(region, frame[3:8, 2:6])
    assert crop_frame(frame, None) is frame


def test_colour_conversion_from_opencv_bgr() -> None:
    bgr = scene(2, colour=True)
    rgb = convert_frame(bgr, "rgb8")
    assert rgb.shape == (HEIGHT, WIDTH, 3) and rgb.flags.c_contiguous
    assert np.array_equal(rgb, bgr[..., ::-1])
    grey = convert_frame(bgr, "mono8")
    b, g, r = (bgr[..., k].astype(float) for k in range(3))
    luma = 0.299 * r + 0.587 * g + 0.114 * b  # ITU-R BT.601, as OpenCV's BGR2GRAY
    assert grey.shape == (HEIGHT, WIDTH) and grey.dtype == np.uint8
    assert np.abs(grey.astype(float) - luma).max() <= 1.0
    flat = scene(2, colour=False)
    assert np.array_equal(convert_frame(flat, "mono8"), flat[..., 0])  # grey stays exact
    assert np.array_equal(convert_frame(flat[..., 0], "mono8"), flat[..., 0])
    assert np.array_equal(convert_frame(flat[..., 0], "rgb8"), flat)
    bgra = np.concatenate([bgr, np.full((HEIGHT, WIDTH, 1), 7, np.uint8)], axis=-1)
    assert np.array_equal(convert_frame(bgra, "rgb8"), rgb)
    cropped = convert_frame(crop_frame(bgr, CROP), "rgb8")  # a non-contiguous view converts too
    assert np.array_equal(cropped, rgb[CROP.y : CROP.y + CROP.height, CROP.x : CROP.x + CROP.width])
    with pytest.raises(VideoDeviceError, match="8-bit"):
        convert_frame(bgr.astype(np.uint16), "mono8")


def test_image_messages_survive_cdr_in_both_encodings() -> None:
    rgb = scene(1, colour=True)[..., ::-1]
    msg = decode(encode(image_from_array(rgb, stamp_ns=1_700_000_000_123_456_789, frame_id="probe")),
                 msgtype_of(image_from_array(rgb, stamp_ns=0, frame_id="")))
    assert (msg.encoding, msg.width, msg.height, msg.step, msg.header.frame_id) == ("rgb8", WIDTH, HEIGHT,
                                                                                     3 * WIDTH, "probe")
    assert stamp_ns_of(msg) == 1_700_000_000_123_456_789
    assert np.array_equal(pixels_of(msg), rgb)
    grey = scene(1, colour=False)[..., 0]
    mono = image_from_array(grey, stamp_ns=5, frame_id="probe")
    assert mono.encoding == "mono8" and np.array_equal(array_from_image(mono), grey)


def test_rate_gate_drops_what_comes_sooner_than_one_period_after_the_last_published() -> None:
    stamps_ns = [k * 10_000_000 for k in range(12)]  # a frame every 10 ms
    published: list[int] = []
    last: int | None = None
    for stamp in stamps_ns:
        if passes_rate_gate(stamp, last, 30.0):  # period 33.3 ms
            published.append(stamp)
            last = stamp
    assert published == [0, 40_000_000, 80_000_000]
    assert all(passes_rate_gate(s, s - 1, None) for s in stamps_ns)  # no rate: no gate
    assert passes_rate_gate(100_000_000, 0, 10.0) and not passes_rate_gate(99_999_999, 0, 10.0)


def test_backoff_doubles_to_its_cap_and_stalls_are_seen_after_their_time() -> None:
    assert [retry_delay_s(k, 0.5, 5.0) for k in range(6)] == [0.5, 1.0, 2.0, 4.0, 5.0, 5.0]
    assert retry_delay_s(10_000, 0.5, 5.0) == 5.0
    assert not is_stalled(2_000_000_000, 1_000_000_000, 1.0)
    assert is_stalled(2_000_000_001, 1_000_000_000, 1.0)


# --------------------------------------------------------------------------------------------------
# The operator on files.


def test_every_frame_of_a_file_arrives_in_order_cropped_then_the_operator_ends(tmp_path: Path) -> None:
    frames = [scene(k, colour=False) for k in range(14)]
    path = write_video(tmp_path / "grey.avi", frames)
    out = run_source(VideoCapture, config={"device": str(path), "crop": CROP.model_dump()}, timeout_s=30)
    got = images(out)
    assert [bar_index(pixels_of(m), CROP.x) for m in got] == list(range(14))
    for index, msg in enumerate(got):
        assert (msg.encoding, msg.width, msg.height, msg.header.frame_id) == ("mono8", 136, 100, "probe")
        assert np.array_equal(pixels_of(msg), crop_frame(frames[index], CROP)[..., 0]), f"frame {index}"
    stamps = [stamp_ns_of(m) or 0 for m in got]
    assert stamps == sorted(stamps) and stamps[0] > 1_600_000_000 * 10**9  # receive clock, not file time
    statuses = [m for port, m in out if port == "status"]
    assert statuses[0].state == "connected" and "160x120" in statuses[0].detail
    assert statuses[-1].state == "disconnected" and statuses[-1].detail == "end of file after 14 frames"
    assert statuses[-1].received == 14 and statuses[-1].peer == str(path)
    assert out[-1][0] == "status"  # nothing after the end


def test_a_slow_consumer_loses_no_frame_of_a_file(tmp_path: Path) -> None:
    """Files hold the reader back when publishing is slow (a live device would drop its oldest frame)."""
    path = write_video(tmp_path / "slow.avi", [scene(k, colour=False) for k in range(12)])
    out: list[tuple[str, Any]] = []
    ended = threading.Event()

    def slow_publish(outputs: list[tuple[str, Any]]) -> None:
        ended.wait(0.02)  # 20 ms a message: the reader decodes a 160x120 frame far faster
        out.extend(outputs)

    host = OperatorHost(VideoCapture, operator_id="cam", wired_inputs=[], config={"device": str(path)})
    host.setup()
    runner = SourceRunner(host, slow_publish, on_end=ended.set)
    runner.start()
    assert ended.wait(30)
    runner.stop()
    assert runner.error is None
    assert [bar_index(pixels_of(m), 0) for m in images(out)] == list(range(12))


def test_rgb8_without_crop_keeps_the_full_frame_and_the_colours(tmp_path: Path) -> None:
    frames = [scene(k, colour=True) for k in range(6)]
    path = write_video(tmp_path / "colour.avi", frames)
    out = run_source(VideoCapture, config={"device": str(path), "encoding": "rgb8", "frame_id": "screen"},
                     timeout_s=30)
    got = images(out)
    assert len(got) == 6
    for index, msg in enumerate(got):
        assert (msg.encoding, msg.width, msg.height, msg.header.frame_id) == ("rgb8", WIDTH, HEIGHT, "screen")
        assert np.array_equal(pixels_of(msg), frames[index][..., ::-1]), f"frame {index}"
        assert bar_index(pixels_of(msg), 0) == index


def test_looping_a_file_starts_again_at_its_first_frame(tmp_path: Path) -> None:
    path = write_video(tmp_path / "short.avi", [scene(k, colour=False) for k in range(5)])
    out = run_source(VideoCapture, config={"device": str(path), "loop": True}, max_outputs=14, timeout_s=30)
    got = images(out)[:13]
    assert [bar_index(pixels_of(m), 0) for m in got] == [0, 1, 2, 3, 4] * 2 + [0, 1, 2]


def test_frame_rate_gate_on_a_paced_file_keeps_published_frames_a_period_apart(tmp_path: Path) -> None:
    path = write_video(tmp_path / "paced.avi", [scene(k, colour=False) for k in range(15)], fps=30.0)
    out = run_source(VideoCapture, config={"device": str(path), "pace": True, "frame_rate_hz": 10.0},
                     timeout_s=30)
    got = images(out)
    indices = [bar_index(pixels_of(m), 0) for m in got]
    assert 1 <= len(got) < 15 and indices == sorted(set(indices)) and indices[0] == 0
    stamps = [stamp_ns_of(m) or 0 for m in got]
    assert all(b - a >= 100_000_000 for a, b in itertools.pairwise(stamps))
    final = [m for port, m in out if port == "status"][-1]
    assert final.received == 15  # every frame was read; the gate only chose which to publish


def test_a_crop_larger_than_the_frames_fails_on_the_first_frame_naming_file_and_sizes(tmp_path: Path) -> None:
    path = write_video(tmp_path / "small.avi", [scene(0, colour=False)])
    with pytest.raises(VideoDeviceError) as err:
        run_source(VideoCapture, config={"device": str(path), "crop": {"x": 40, "y": 0, "width": 136,
                                                                       "height": 100}})
    assert str(path) in str(err.value) and "160x120" in str(err.value) and "width: 136" in str(err.value)


def test_a_device_that_does_not_open_fails_setup_naming_it(tmp_path: Path) -> None:
    with pytest.raises(VideoDeviceError, match=r"video device '/dev/video77' did not open \(OpenCV "
                                               r"VideoCapture.isOpened\(\) is False\): no such device"):
        run_source(VideoCapture, config={"device": "/dev/video77"})
    with pytest.raises(VideoDeviceError, match=r"video device 77 \(/dev/video77\) did not open"):
        run_source(VideoCapture, config={"device": "77"})
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"not a video" * 100)
    with pytest.raises(VideoDeviceError, match=r"junk\.avi' did not open .*not a video OpenCV can decode"):
        run_source(VideoCapture, config={"device": str(junk)})
    with pytest.raises(VideoDeviceError, match="loop and pace apply to video files only"):
        run_source(VideoCapture, config={"device": "/dev/video77", "loop": True})


# --------------------------------------------------------------------------------------------------
# A live device: a FIFO is "live" (not a regular file), so its end is a lost device, not the end.


def _unblock_fifo_opens(fifo: Path) -> None:
    """Release an open() of the FIFO still waiting for a writer (a reopen the stop left pending)."""
    for _ in range(20):
        try:
            os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        except OSError:  # ENXIO: no reader waiting
            return


def test_a_live_device_that_stops_delivering_is_reported_and_reopened(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    stream = write_video(tmp_path / "stream.avi", [scene(k, colour=False) for k in range(10)]).read_bytes()
    fifo = tmp_path / "grabber"
    os.mkfifo(fifo)
    out: list[tuple[str, Any]] = []
    lock = threading.Lock()
    first_loss, stalled, second_loss = threading.Event(), threading.Event(), threading.Event()

    def collect(outputs: list[tuple[str, Any]]) -> None:
        with lock:
            out.extend(outputs)
            losses = sum(1 for port, msg in out if port == "status" and msg.state == "disconnected")
            if losses >= 1:
                first_loss.set()
            if losses >= 2:
                second_loss.set()
            if any(port == "status" and msg.state == "stalled" and msg.received > 10 for port, msg in outputs):
                stalled.set()

    def device() -> None:
        """Delivers a stream and hangs up; after the reopen, another that goes quiet before hanging up
        (the demuxer holds its last frame until it sees more data or the end)."""
        with open(fifo, "wb") as fh:
            fh.write(stream)
        if not first_loss.wait(20):
            return
        with open(fifo, "wb") as fh:
            fh.write(stream)
            fh.flush()
            stalled.wait(20)

    writer = threading.Thread(target=device, daemon=True)
    writer.start()
    host = OperatorHost(VideoCapture, operator_id="cam", wired_inputs=[],
                        config={"device": str(fifo), "retry_initial_s": 0.05, "stall_after_s": 1.0})
    host.setup()
    runner = SourceRunner(host, collect)
    runner.start()
    try:
        assert second_loss.wait(30), f"states so far: {states(out)}"
    finally:
        runner.stop()
        first_loss.set()
        stalled.set()
        writer.join(5)
        _unblock_fifo_opens(fifo)  # the third open, waiting for a device that does not come back
    assert runner.error is None
    got = [bar_index(pixels_of(m), 0) for m in images(out)]
    # A live device keeps the freshest frames: the reader drops some when publishing falls behind,
    # and says how many (how many is the machine's doing: 3 in an idle CI run, so no bound on it
    # beyond "not a whole stream"). What arrives is the streams in order, less those.
    dropped = sum(int(r.getMessage().split(": ")[-1].split()[0]) for r in caplog.records
                  if "frames dropped because publishing fell behind" in r.getMessage())
    assert len(got) + dropped == 20 and dropped < 10
    expected = iter(list(range(10)) * 2)
    assert all(any(k == e for e in expected) for k in got), got  # an ordered subsequence
    # A loaded machine may pause a stream for over stall_after_s anywhere: such extra stalls are true
    # reports, so each segment between losses is compared by whether it stalled, not how often.
    segments: list[list[str]] = [[]]
    for state in states(out):
        segments[-1].append(state)
        if state == "disconnected":
            segments.append([])
    assert segments[0][0] == "connected" and segments[0][-1] == "disconnected"
    assert segments[1][:2] == ["connecting", "connected"] and "stalled" in segments[1]
    assert segments[1][-2:] == ["connected", "disconnected"]  # the held frame, then the hang-up
    assert segments[2][:1] == ["connecting"]
    lost = [m for port, m in out if port == "status" and m.state == "disconnected"]
    assert 10 - dropped <= lost[0].received <= 10 and lost[1].received == len(got)  # published, less drops
    assert "read() returned False" in lost[0].detail
    assert [m.peer for m in lost] == [str(fifo)] * 2


def test_a_device_whose_open_hangs_fails_setup_after_open_timeout(tmp_path: Path) -> None:
    fifo = tmp_path / "silent"
    os.mkfifo(fifo)  # opening a FIFO for reading blocks until a writer comes: a wedged device
    try:
        with pytest.raises(VideoDeviceError, match=r"silent' did not open within open_timeout_s=0\.3 s"):
            run_source(VideoCapture, config={"device": str(fifo), "open_timeout_s": 0.3})
    finally:
        _unblock_fifo_opens(fifo)
