"""The video bridge in a live flow: VideoCapture reads a video written here (800x600, as the rig's
grabber delivers), Echo consumes every image, and the recording holds every frame in order with the
pixels of the crop. A device that does not open stops the flow at its start, naming the device."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from sonoflow.mcapio import read_recording
from sonoflow.messages import array_from_image, decode, stamp_ns_of
from tests.conftest import run_cli

FLOW = "tests/flows/video-capture.yaml"
CROP_X, CROP_Y, CROP_W, CROP_H = 8, 8, 256, 192  # as in the flow file
BAR_X0, BAR_W = 12, 4


def grabbed_screen(index: int, width: int = 800, height: int = 600) -> np.ndarray:
    """A grey BGR screen (gradient below 200) with a 255 bar at column BAR_X0 + 8 * index."""
    yy, xx = np.mgrid[0:height, 0:width]
    grey = ((xx + 2 * yy) % 200).astype(np.uint8)
    grey[:, BAR_X0 + 8 * index : BAR_X0 + 8 * index + BAR_W] = 255
    return np.repeat(grey[..., None], 3, axis=-1)


def write_video(path: Path, frames: list[np.ndarray]) -> Path:
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 30.0, (width, height))
    assert writer.isOpened()
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


def test_every_grabbed_frame_is_published_cropped_consumed_and_recorded_in_order(tmp_path: Path) -> None:
    frames = [grabbed_screen(k) for k in range(20)]
    video = write_video(tmp_path / "screen.avi", frames)
    rec = tmp_path / "video.mcap"
    result = run_cli("run", FLOW, "--record", str(rec), "--set", f"cam.device={video}")
    assert result.returncode == 0, result.stderr
    recording = read_recording(rec)
    published = list(recording.messages(keys=["video/cam/image"]))
    echoed = list(recording.messages(keys=["video/echo/image"]))
    assert [m.sequence for m in published] == list(range(1, 21))
    assert [m.payload for m in echoed] == [m.payload for m in published]  # the consumer got every frame
    stamps = []
    for index, m in enumerate(published):
        image = decode(m.payload, m.msgtype)
        assert (image.encoding, image.width, image.height, image.header.frame_id) == ("mono8", CROP_W, CROP_H,
                                                                                      "probe")
        pixels = array_from_image(image)
        expected = frames[index][CROP_Y : CROP_Y + CROP_H, CROP_X : CROP_X + CROP_W, 0]
        assert np.array_equal(pixels, expected), f"frame {index}"
        bar = np.flatnonzero((pixels == 255).all(axis=0))
        assert int((bar[0] + CROP_X - BAR_X0) // 8) == index
        stamps.append(stamp_ns_of(image) or 0)
    assert stamps == sorted(stamps)
    status = [decode(m.payload, m.msgtype) for m in recording.messages(keys=["video/cam/status"])]
    assert status[0].state == "connected" and status[0].peer == str(video)
    assert (status[-1].state, status[-1].received) == ("disconnected", 20)
    assert status[-1].detail == "end of file after 20 frames"


def test_a_device_that_does_not_open_fails_the_start_naming_the_device(tmp_path: Path) -> None:
    result = run_cli("run", FLOW, "--no-record", "--set", "cam.device=/dev/video77")
    assert result.returncode != 0
    assert ("video device '/dev/video77' did not open (OpenCV VideoCapture.isOpened() is False): "
            "no such device") in result.stderr
    assert "[cam] failed to start" in result.stderr


def test_a_crop_outside_the_grabbed_frames_fails_the_flow_naming_the_file_and_sizes(tmp_path: Path) -> None:
    video = write_video(tmp_path / "small.avi", [grabbed_screen(0, width=200, height=150)])
    result = run_cli("run", FLOW, "--no-record", "--set", f"cam.device={video}")
    assert result.returncode != 0
    assert f"does not fit the 200x150 frames of video file '{video}'" in result.stderr
    assert "crop {x: 8, y: 8, width: 256, height: 192}" in result.stderr
