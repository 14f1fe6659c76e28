"""Video capture bridge: a UVC frame grabber (an Epiphan DVI2USB on the scanner's video out, 800x600 at
30 fps) or a video file, published as the ``image`` the ultrasound emulator publishes.

The grabber sees the scanner's whole screen; ``crop`` cuts out the B-mode image so downstream operators
get what they got from the emulator (mono8, frame_id "probe") and do not notice the swap. Frames are
stamped on receipt (the grabber has no clock of its own worth trusting), right after ``read()`` returns.

``read()`` runs on a reader thread of its own, so a grabber that goes quiet is reported "stalled" while
``read()`` still blocks, and a file is decoded while the previous frame is converted and published.
A file ends the operator after its last frame; a live device that stops delivering is reported
"disconnected" and reopened with backoff. The frame maths (crop, colour conversion, rate gate) are plain
functions at the top, tested directly.
"""

from __future__ import annotations

import os
import queue
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sonoflow.messages import BridgeStatus, Image, header, image_from_array
from sonoflow.operator import Context, Source, SourceIO

Encoding = Literal["mono8", "rgb8"]
DeviceKind = Literal["index", "device", "url", "file"]


class VideoDeviceError(RuntimeError):
    """The device (or file) named in the config could not be opened or does not fit the config."""


class Crop(BaseModel):
    """The image region of the grabbed screen, in pixels of the full frame."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    x: int = Field(ge=0)
    y: int = Field(ge=0)
    width: int = Field(gt=0)
    height: int = Field(gt=0)


# --------------------------------------------------------------------------------------------------
# Pure parts: what the device is, what a frame becomes.


def parse_device(device: int | str) -> int | str:
    """A string of digits means a device index (as ``--set cam.device=0`` or a quoted YAML value gives)."""
    if isinstance(device, str) and device.strip().isdigit():
        return int(device.strip())
    return device


def device_kind(device: int | str) -> DeviceKind:
    """An index or a /dev path, a network stream, or a file (anything else: its end ends the operator).

    An existing path that is not a regular file (a character device, a FIFO) is a live device too.
    """
    if isinstance(device, int):
        return "index"
    if "://" in device:
        return "url"
    path = Path(device)
    if device.startswith("/dev/") or (path.exists() and not path.is_file()):
        return "device"
    return "file"


def describe_device(device: int | str) -> str:
    """How messages name the device: ``video device '/dev/video7'``, ``video device 0 (/dev/video0)``,
    ``video stream 'rtsp://...'``, ``video file 'sweep.avi'``."""
    if isinstance(device, int):
        return f"video device {device} (/dev/video{device})"
    noun = {"url": "stream", "file": "file"}.get(device_kind(device), "device")
    return f"video {noun} {device!r}"


def open_failure_reason(device: int | str) -> str:
    """A best guess at why OpenCV would not open ``device`` (it says nothing itself)."""
    kind = device_kind(device)
    if kind == "url":
        return "could not connect, or the stream's format is not supported"
    path = Path(f"/dev/video{device}" if isinstance(device, int) else device)
    if not path.exists():
        return "no such device" if kind != "file" else "no such file"
    if not os.access(path, os.R_OK):
        return "no permission to read it" + (" (is the user in the 'video' group?)" if kind != "file" else "")
    if kind == "file":
        return "not a video OpenCV can decode (format or codec not supported)"
    return "the device is busy (another program has it open) or is not a capture device"


def check_crop(crop: Crop | None, frame_width: int, frame_height: int, device: int | str) -> None:
    """Raise VideoDeviceError if ``crop`` does not lie inside a ``frame_width`` x ``frame_height`` frame."""
    if crop is None:
        return
    if crop.x + crop.width > frame_width or crop.y + crop.height > frame_height:
        raise VideoDeviceError(
            f"crop {{x: {crop.x}, y: {crop.y}, width: {crop.width}, height: {crop.height}}} "
            f"(reaching x={crop.x + crop.width}, y={crop.y + crop.height}) does not fit the "
            f"{frame_width}x{frame_height} frames of {describe_device(device)}"
        )


def crop_frame(frame: np.ndarray, crop: Crop | None) -> np.ndarray:
    """The crop region of ``frame`` (rows, cols[, channels]) as a view; the whole frame without a crop."""
    if crop is None:
        return frame
    return frame[crop.y : crop.y + crop.height, crop.x : crop.x + crop.width]


def convert_frame(frame: np.ndarray, encoding: Encoding) -> np.ndarray:
    """OpenCV's BGR (or BGRA, or grey) frame as a contiguous mono8 (rows, cols) or rgb8 (rows, cols, 3)."""
    if frame.dtype != np.uint8:
        raise VideoDeviceError(f"video frames must be 8-bit, got {frame.dtype} {frame.shape}")
    channels = 1 if frame.ndim == 2 else frame.shape[2]
    codes = {
        ("mono8", 3): cv2.COLOR_BGR2GRAY,
        ("mono8", 4): cv2.COLOR_BGRA2GRAY,
        ("rgb8", 1): cv2.COLOR_GRAY2RGB,
        ("rgb8", 3): cv2.COLOR_BGR2RGB,
        ("rgb8", 4): cv2.COLOR_BGRA2RGB,
    }
    if encoding == "mono8" and channels == 1:
        return np.ascontiguousarray(frame.reshape(frame.shape[0], frame.shape[1]))
    code = codes.get((encoding, channels))
    if code is None:
        raise VideoDeviceError(f"cannot convert a {channels}-channel frame to {encoding}")
    return np.ascontiguousarray(cv2.cvtColor(frame, code))


def passes_rate_gate(stamp_ns: int, last_published_ns: int | None, rate_hz: float | None) -> bool:
    """Publish at most ``rate_hz``: a frame received sooner than 1/rate after the last published one is
    dropped. No gate without a rate. (Gate a 30 fps grabber at 15 Hz, not at 30: receive jitter would
    drop frames that come a hair early.)"""
    if rate_hz is None or last_published_ns is None:
        return True
    return stamp_ns - last_published_ns >= 1e9 / rate_hz


def is_stalled(now_ns: int, last_frame_ns: int, stall_after_s: float) -> bool:
    """No frame for longer than ``stall_after_s``."""
    return now_ns - last_frame_ns > stall_after_s * 1e9


def retry_delay_s(attempt: int, initial_s: float, max_s: float) -> float:
    """Reopen backoff: ``initial_s`` doubled per failed attempt (0-based), capped at ``max_s``."""
    return float(min(max_s, initial_s * 2.0 ** min(attempt, 30)))


# --------------------------------------------------------------------------------------------------
# Threads around OpenCV: an open that may hang, a read() that may block.


class _Opener:
    """``cv2.VideoCapture(device)`` on a thread of its own, so an open that hangs (a wedged driver, a
    stream that never answers) cannot hang the flow's start; it cannot be aborted, only waited for."""

    def __init__(self, device: int | str) -> None:
        self._device = device
        self._done = threading.Event()
        self.capture: cv2.VideoCapture | None = None
        self.error: BaseException | None = None
        threading.Thread(target=self._main, name="video-open", daemon=True).start()

    def _main(self) -> None:
        try:
            self.capture = cv2.VideoCapture(self._device)
        except BaseException as exc:  # cv2.error for some inputs; handed to whoever waits
            self.error = exc
        finally:
            self._done.set()

    def wait(self, seconds: float) -> bool:
        """True once the open has returned (opened or not)."""
        return self._done.wait(seconds)

    def opened(self) -> cv2.VideoCapture | None:
        """The capture if it opened; None (and released) if not."""
        cap = self.capture
        if cap is not None and cap.isOpened():
            return cap
        if cap is not None:
            cap.release()
        return None


@dataclass(frozen=True)
class _Frame:
    pixels: np.ndarray
    stamp_ns: int


@dataclass(frozen=True)
class _End:
    """read() returned False: the file ended, or the live device stopped delivering."""

    frames: int


@dataclass(frozen=True)
class _Failed:
    error: BaseException


class _Reader(threading.Thread):
    """Calls ``read()`` in a loop and queues each frame with its receive stamp.

    A file's frames all get through (the reader waits for room); a live device's newest frame wins (the
    oldest queued frame is dropped), so a slow consumer sees fresh frames rather than a growing lag.
    """

    def __init__(self, cap: cv2.VideoCapture, io: SourceIO, *, live: bool, pace_fps: float | None,
                 loop: bool) -> None:
        super().__init__(name="video-read", daemon=True)
        self._cap = cap
        self._io = io
        self._live = live
        self._pace_fps = pace_fps
        self._loop = loop
        self.frames: queue.Queue[_Frame | _End | _Failed] = queue.Queue(maxsize=2 if live else 4)
        self.halt = threading.Event()
        self.dropped_late = 0

    def run(self) -> None:
        try:
            self._read_all()
        except BaseException as exc:  # handed to the source thread, which raises it
            self._put(_Failed(exc))

    def _read_all(self) -> None:
        frames = since_rewind = 0
        start_ns = self._io.receive_stamp_ns()
        while not self.halt.is_set():
            if self._pace_fps:
                due_s = (start_ns + frames * 1e9 / self._pace_fps - self._io.receive_stamp_ns()) / 1e9
                if due_s > 0 and self.halt.wait(due_s):
                    return
            ok, pixels = self._cap.read()
            stamp_ns = self._io.receive_stamp_ns()
            if not ok:
                if self._loop and since_rewind > 0 and self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0):
                    since_rewind = 0
                    continue
                self._put(_End(frames))
                return
            frames += 1
            since_rewind += 1
            self._put(_Frame(pixels, stamp_ns))

    def _put(self, item: _Frame | _End | _Failed) -> None:
        if self._live:
            while True:
                try:
                    self.frames.put_nowait(item)
                    return
                except queue.Full:
                    try:
                        self.frames.get_nowait()
                        self.dropped_late += 1
                    except queue.Empty:
                        pass
        while not self.halt.is_set():
            try:
                self.frames.put(item, timeout=0.1)
                return
            except queue.Full:
                continue


# --------------------------------------------------------------------------------------------------
# The operator.


class VideoCapture(Source):
    """Frames from a UVC grabber, a video stream or a file, cropped and converted, stamped on receipt."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        device: int | str = Field(description="device index, /dev path, stream URL or video file")
        width: int | None = Field(None, gt=0, description="frame width to ask a live device for")
        height: int | None = Field(None, gt=0, description="frame height to ask a live device for")
        frame_rate_hz: float | None = Field(None, gt=0, description="publish at most this rate; None: every frame")
        pace: bool = Field(False, description="files: read at the file's fps instead of as fast as possible")
        loop: bool = Field(False, description="files: start again at the end instead of ending")
        crop: Crop | None = None
        encoding: Encoding = "mono8"
        frame_id: str = "probe"
        open_timeout_s: float = Field(5.0, gt=0)
        stall_after_s: float = Field(1.0, gt=0, description="report 'stalled' after this long without a frame")
        retry_initial_s: float = Field(0.5, gt=0, description="first reopen backoff of a live device")
        retry_max_s: float = Field(5.0, gt=0, description="longest reopen backoff")

    outputs = {"image": Image, "status": BridgeStatus}

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        self._device = parse_device(cfg.device)
        self._kind = device_kind(self._device)
        self._live = self._kind != "file"
        if self._live and (cfg.loop or cfg.pace):
            raise VideoDeviceError(
                f"loop and pace apply to video files only; {describe_device(self._device)} is live"
            )
        self._received = self._published = self._gated = 0
        self._state = ""
        self._last_frame_ns = 0
        self._last_published_ns: int | None = None
        self._checked_shape: tuple[int, ...] | None = None
        opener = _Opener(self._device)
        if not opener.wait(cfg.open_timeout_s):
            raise VideoDeviceError(
                f"{describe_device(self._device)} did not open within open_timeout_s="
                f"{cfg.open_timeout_s:g} s (OpenCV VideoCapture() has not returned)"
            )
        if opener.error is not None:
            raise VideoDeviceError(
                f"{describe_device(self._device)} did not open: {opener.error}"
            ) from opener.error
        cap = opener.opened()
        if cap is None:
            raise VideoDeviceError(
                f"{describe_device(self._device)} did not open (OpenCV VideoCapture.isOpened() "
                f"is False): {open_failure_reason(self._device)}"
            )
        self._cap: cv2.VideoCapture | None = cap
        self._configure(cap, ctx)

    def _configure(self, cap: cv2.VideoCapture, ctx: Context) -> None:
        cfg = ctx.config
        if self._live:
            if cfg.width is not None:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width)
            if cfg.height is not None:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height)
        got = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        asked = (cfg.width or got[0], cfg.height or got[1])
        if asked != got:
            ctx.log.warning("%s gives %dx%d frames, not the %dx%d asked for%s",
                            describe_device(self._device), *got, *asked,
                            "" if self._live else " (a file's size cannot be changed)")

    def _describe(self, cap: cv2.VideoCapture) -> str:
        width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        try:
            backend = cap.getBackendName()
        except cv2.error:
            backend = "?"
        return f"{width}x{height} at {cap.get(cv2.CAP_PROP_FPS):g} fps ({backend})"

    def _status(self, io: SourceIO, ctx: Context, state: str, detail: str) -> None:
        now_ns = io.receive_stamp_ns()
        idle_s = (now_ns - self._last_frame_ns) / 1e9 if self._last_frame_ns else 0.0
        self._state = state
        io.emit("status", BridgeStatus(
            header=header(now_ns, ctx.config.frame_id), state=state, peer=str(self._device), detail=detail,
            received=self._received, idle_s=idle_s,
        ))

    def run_source(self, ctx: Context, io: SourceIO) -> None:
        cfg = ctx.config
        cap = self._cap
        try:
            if cap is None:
                return
            self._last_frame_ns = io.receive_stamp_ns()
            self._status(io, ctx, "connected", self._describe(cap))
            while True:
                outcome = self._stream(cap, ctx, io)
                cap = self._cap = None
                if outcome == "stopped":
                    return
                if outcome == "ended":
                    self._status(io, ctx, "disconnected", f"end of file after {self._received} frames")
                    return
                self._status(io, ctx, "disconnected", f"read() returned False after {self._received} frames; "
                                                      "reopening")
                cap = self._reopen(ctx, io)
                if cap is None:
                    return
                self._cap = cap
        finally:
            ctx.log.info("%s: %d frames read, %d published, %d dropped by frame_rate_hz=%s",
                         describe_device(self._device), self._received, self._published, self._gated,
                         cfg.frame_rate_hz)

    def _stream(self, cap: cv2.VideoCapture, ctx: Context, io: SourceIO) -> str:
        """Publish frames until the stop ("stopped"), the file's end ("ended") or a lost device ("lost")."""
        cfg = ctx.config
        fps = cap.get(cv2.CAP_PROP_FPS)
        reader = _Reader(cap, io, live=self._live, pace_fps=fps if cfg.pace and fps > 0 else None, loop=cfg.loop)
        reader.start()
        poll_s = min(0.1, cfg.stall_after_s / 2)
        try:
            while not io.stopping():
                try:
                    item = reader.frames.get(timeout=poll_s)
                except queue.Empty:
                    if self._state == "connected" and is_stalled(io.receive_stamp_ns(), self._last_frame_ns,
                                                                 cfg.stall_after_s):
                        self._status(io, ctx, "stalled", f"no frame for {cfg.stall_after_s:g} s")
                    continue
                if isinstance(item, _Failed):
                    raise item.error
                if isinstance(item, _End):
                    return "lost" if self._live else "ended"
                self._publish(item, ctx, io)
            return "stopped"
        finally:
            reader.halt.set()
            reader.join(timeout=2.0)
            if reader.dropped_late:
                ctx.log.warning("%s: %d frames dropped because publishing fell behind",
                                describe_device(self._device), reader.dropped_late)
            if reader.is_alive():  # read() still blocks in the driver: releasing under it could crash
                ctx.log.warning("%s: read() did not return; leaving the capture open",
                                describe_device(self._device))
            else:
                cap.release()

    def _publish(self, frame: _Frame, ctx: Context, io: SourceIO) -> None:
        cfg = ctx.config
        previous_ns = self._last_frame_ns
        self._received += 1
        self._last_frame_ns = frame.stamp_ns
        if self._state != "connected":
            self._status(io, ctx, "connected", f"frames again after {(frame.stamp_ns - previous_ns) / 1e9:.1f} s")
        shape = frame.pixels.shape
        if shape != self._checked_shape:
            check_crop(cfg.crop, shape[1], shape[0], self._device)
            self._checked_shape = shape
        if not passes_rate_gate(frame.stamp_ns, self._last_published_ns, cfg.frame_rate_hz):
            self._gated += 1
            return
        self._last_published_ns = frame.stamp_ns
        pixels = convert_frame(crop_frame(frame.pixels, cfg.crop), cfg.encoding)
        io.emit("image", image_from_array(pixels, stamp_ns=frame.stamp_ns, frame_id=cfg.frame_id))
        self._published += 1

    def _reopen(self, ctx: Context, io: SourceIO) -> cv2.VideoCapture | None:
        """Open the device again, with backoff, until it opens (the capture) or the flow stops (None)."""
        cfg = ctx.config
        self._status(io, ctx, "connecting", f"reopening {describe_device(self._device)}")
        attempt = 0
        while not io.stopping():
            opener = _Opener(self._device)
            waited_s, warned = 0.0, False
            while not opener.wait(0.1):  # an open cannot be aborted: wait for it, but notice the stop
                waited_s += 0.1
                if io.stopping():
                    return None
                if waited_s >= cfg.open_timeout_s and not warned:
                    warned = True
                    ctx.log.warning("%s: open has not returned after %g s",
                                    describe_device(self._device), cfg.open_timeout_s)
            cap = opener.opened()
            if cap is not None:
                self._configure(cap, ctx)
                self._status(io, ctx, "connected", self._describe(cap))
                return cap
            delay_s = retry_delay_s(attempt, cfg.retry_initial_s, cfg.retry_max_s)
            attempt += 1
            ctx.log.warning("%s did not reopen (%s); next try in %.1f s",
                            describe_device(self._device), opener.error or open_failure_reason(self._device),
                            delay_s)
            if io.wait(delay_s):
                return None
        return None

    def on_stop(self, ctx: Context) -> None:
        cap, self._cap = getattr(self, "_cap", None), None
        if cap is not None:
            cap.release()
        return None
