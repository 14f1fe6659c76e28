"""Plays a PLUS tracked sequence as PLUS would stream it: per frame ``probe_pose``, ``image_info`` and
``image``, stamped with the file's timestamps, so a recorded lab sweep runs through our operators.

The pose is of our probe convention (``operators.compounding.probe_from_image_linear``: origin at the
middle of the first row, x along the columns, z down the rows, y = z x x), computed from
``ProbeToReference @ ImageToProbe`` and made rigid (the nearest rotation; PLUS's calibration is
affine); the pixel spacings come from the calibration. A frame whose transforms are not OK is sent
without a pose, as a tracker that lost the probe would, so downstream counts it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from operators.compounding import probe_from_image_linear
from operators.compounding.plus import mf_frames
from operators.plus.sequence import read_config, read_sequence
from sonoflow.messages import Image, PoseStamped, UsImageInfo, header, image_from_array, message_class
from sonoflow.operator import Context, Source, SourceIO


def rigid_probe_pose(world_from_image: np.ndarray, rows: int, cols: int) -> tuple[np.ndarray, float, float]:
    """World-from-probe (rigid, mm) in our convention and the (axial, lateral) spacing in mm."""
    lateral = float(np.linalg.norm(world_from_image[:3, 0]))
    axial = float(np.linalg.norm(world_from_image[:3, 1]))
    x, z = world_from_image[:3, 0] / lateral, world_from_image[:3, 1] / axial
    u, _, vt = np.linalg.svd(np.column_stack([x, np.cross(z, x), z]))
    rot = u @ vt
    m = np.eye(4)
    m[:3, :3] = rot if np.linalg.det(rot) > 0 else u @ np.diag([1, 1, -1]) @ vt
    # The probe origin: where our image-to-probe puts it, the middle of the first row.
    centre = world_from_image @ np.array([(cols - 1) / 2, 0.0, 0.0, 1.0])
    m[:3, 3] = centre[:3]
    return m, axial, lateral


def pose_message(world_from_probe_mm: np.ndarray, stamp_ns: int, frame_id: str) -> Any:
    from scipy.spatial.transform import Rotation

    pose_cls, point_cls, quat_cls = (message_class(f"geometry_msgs/msg/{t}") for t in ("Pose", "Point", "Quaternion"))
    qx, qy, qz, qw = (float(v) for v in Rotation.from_matrix(world_from_probe_mm[:3, :3]).as_quat())
    p = world_from_probe_mm[:3, 3] / 1e3
    return PoseStamped(header=header(stamp_ns, frame_id), pose=pose_cls(
        position=point_cls(x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=quat_cls(x=qx, y=qy, z=qz, w=qw)))


class PlusSequencePlayer(Source):
    """A PLUS ``.igs.mha`` sweep as a stream (stamps from the file); ends after the last frame."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        sequence: str
        config: str = Field(description="the PLUS device-set config with the Image -> Probe calibration")
        rate: float = Field(0.0, ge=0, description="playback speed (1: as recorded); 0: as fast as consumers take")
        reference: str = "Reference"
        frame_id: str = "reference"
        bin_px: int = Field(1, ge=1, le=16, description="average bin x bin pixel blocks (spacing scales with it)")

    outputs = {"probe_pose": PoseStamped, "image_info": UsImageInfo, "image": Image}

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        self.seq = read_sequence(cfg.sequence)
        self.image_to_probe = read_config(cfg.config).image_to_probe
        if not np.isfinite(self.seq.timestamps_s).all():
            raise ValueError(f"{cfg.sequence}: frames without a timestamp")

    def run_source(self, ctx: Context, io: SourceIO) -> None:
        cfg = ctx.config
        frames = mf_frames(self.seq)
        b = cfg.bin_px
        image_to_probe = self.image_to_probe
        if b > 1:  # binned pixel (c, r) is the centre of original pixels b*c .. b*c + b - 1
            n, r0, c0 = frames.shape
            frames = frames[:, : r0 // b * b, : c0 // b * b].reshape(n, r0 // b, b, c0 // b, b).mean(axis=(2, 4))
            frames = np.rint(frames).astype(self.seq.frames.dtype)
            scale = np.diag([b, b, 1.0, 1.0])
            scale[:2, 3] = (b - 1) / 2
            image_to_probe = image_to_probe @ scale
        probe_to_ref, ok = self.seq.probe_to_reference(cfg.reference)
        rows, cols = frames.shape[1:]
        stamps = self.seq.timestamps_s
        for i in range(frames.shape[0]):
            if i and cfg.rate > 0 and io.wait(max(0.0, float(stamps[i] - stamps[i - 1]) / cfg.rate)):
                return
            if io.stopping():
                return
            stamp_ns = round(float(stamps[i]) * 1e9)
            axial, lateral = (float(v) for v in np.linalg.norm(image_to_probe[:3, 1::-1], axis=0))
            if ok[i]:
                pose, axial, lateral = rigid_probe_pose(probe_to_ref[i] @ image_to_probe, rows, cols)
                io.emit("probe_pose", pose_message(pose, stamp_ns, cfg.frame_id))
            io.emit("image_info", UsImageInfo(
                header=header(stamp_ns, "probe"), geometry="linear", axial_spacing_m=axial / 1e3,
                lateral_spacing_m=lateral / 1e3, depth_m=rows * axial / 1e3, aperture_m=cols * lateral / 1e3,
                centre_frequency_hz=0.0, steer_half_angle_deg=0.0))
            io.emit("image", image_from_array(np.ascontiguousarray(frames[i]), stamp_ns=stamp_ns, frame_id="probe"))


def check_round_trip(world_from_image: np.ndarray, rows: int, cols: int) -> float:
    """Largest distance (mm) between a frame's corners placed by PLUS's affine chain and by our rigid pose."""
    pose, axial, lateral = rigid_probe_pose(world_from_image, rows, cols)
    ours = pose @ probe_from_image_linear(rows, cols, axial, lateral)
    px = np.array([[0, 0, 0, 1], [cols - 1, 0, 0, 1], [0, rows - 1, 0, 1], [cols - 1, rows - 1, 0, 1]], float).T
    return float(np.abs((ours @ px - world_from_image @ px)[:3]).max())
