"""``sonoflow compound``: a PLUS tracked sequence into a volume, honouring the PLUS config.

Each frame goes to the reference frame as ``ProbeToReference @ ImageToProbe`` (PLUS's chain, the
calibration from the config); frames whose transforms are missing or not OK are not compounded and
are counted. From the config's ``VolumeReconstruction``: output spacing (and origin/extent when
given, else the bounding box of every frame's clip rectangle, as PLUS does), clip rectangle,
interpolation (NEAREST_NEIGHBOR: pixel-nearest; LINEAR: trilinear splat), compounding mode
(MEAN, MAXIMUM, LATEST) and stick hole filling. Images stored in another orientation than MF are
flipped to MF first, the orientation PLUS's calibration refers to.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from operators.compounding.core import Compounder, Method, VolumeGrid, fill_holes, image_corners_mm
from operators.compounding.nrrd import write_nrrd
from operators.plus.sequence import PlusConfig, TrackedSequence, read_config, read_sequence

_MODES = {"MEAN": "mean", "MAXIMUM": "max", "MAX": "max", "LATEST": "latest"}


@dataclass(frozen=True)
class Reconstruction:
    """A compounded volume, where it had data before and after hole filling, and what was skipped."""

    volume: NDArray[np.float32]
    grid: VolumeGrid
    observed: NDArray[np.bool_]
    filled: NDArray[np.bool_]
    frames_used: int
    frames_without_pose: int

    def __str__(self) -> str:
        return (f"{self.frames_used} frames compounded, {self.frames_without_pose} without a valid pose skipped; "
                f"{self.grid.shape} voxels of {self.grid.spacing_mm} mm at {self.grid.origin_mm} mm; "
                f"{self.observed.mean():.1%} observed, {self.filled.mean():.1%} after hole filling")


def mf_frames(seq: TrackedSequence) -> NDArray[np.generic]:
    """The frames in MF orientation (marked side first, near side at row 0)."""
    orient = seq.orientation.upper()[:2]
    frames = seq.frames
    if orient[0] == "U":
        frames = frames[:, :, ::-1]
    if orient[1:2] == "N":
        frames = frames[:, ::-1, :]
    if orient not in ("MF", "UF", "MN", "UN"):
        raise ValueError(f"unknown UltrasoundImageOrientation {seq.orientation!r}")
    return frames


def reconstruct(seq: TrackedSequence, config: PlusConfig, spacing_mm: float | None = None,
                method: Method | None = None) -> Reconstruction:
    """Compound ``seq`` as the config's VolumeReconstruction asks (``spacing_mm``/``method`` override)."""
    rec = config.reconstruction
    probe_to_ref, ok = seq.probe_to_reference(rec.reference)
    world_from_image = probe_to_ref @ config.image_to_probe
    frames = mf_frames(seq)
    x0, y0 = rec.clip_origin_px
    w, h = rec.clip_size_px or (frames.shape[2], frames.shape[1])
    clip = frames[:, y0: y0 + h, x0: x0 + w]
    shift = np.eye(4)
    shift[:2, 3] = (x0, y0)  # a clipped pixel (c, r) is pixel (c + x0, r + y0) of the frame
    world_from_clip = world_from_image @ shift
    spacing = (spacing_mm,) * 3 if spacing_mm else rec.output_spacing_mm
    if rec.output_origin_mm is not None and rec.output_extent is not None:
        e = rec.output_extent
        origin = tuple(o + e[2 * a] * s for a, (o, s) in enumerate(zip(rec.output_origin_mm, spacing, strict=True)))
        grid = VolumeGrid(origin, spacing, (e[1] - e[0] + 1, e[3] - e[2] + 1, e[5] - e[4] + 1))  # type: ignore[arg-type]
    else:
        corners = np.concatenate([image_corners_mm(m, clip.shape[1], clip.shape[2]) for m in world_from_clip[ok]]) \
            if ok.any() else np.empty((0, 3))
        grid = VolumeGrid.bounding(corners, spacing, margin_mm=max(spacing))
    interp = "linear" if rec.interpolation == "LINEAR" else "nearest"
    comp = Compounder(grid, _MODES.get(rec.compounding, "mean"), method or "pixel", interp)  # type: ignore[arg-type]
    for i in np.flatnonzero(ok):
        comp.add(clip[i], world_from_clip[i])
    volume, observed = comp.volume()
    filled = observed
    if rec.fill_holes:
        volume, filled = fill_holes(volume, observed, rec.stick_length_limit_vox)
    return Reconstruction(volume, grid, observed, filled, int(ok.sum()), int((~ok).sum()))


def compound_sequence(sequence: Path, config: Path, out: Path, spacing_mm: float | None = None,
                      method: Method | None = None) -> Reconstruction:
    """Read, reconstruct and write ``out`` (NRRD, uint8 for 8-bit frames) in the sequence's reference frame."""
    seq = read_sequence(sequence)
    rec = reconstruct(seq, read_config(config), spacing_mm, method)
    vol = np.clip(np.rint(rec.volume), 0, 255).astype(np.uint8) if seq.frames.dtype == np.uint8 else rec.volume
    write_nrrd(out, vol, rec.grid, content=f"compounded from {Path(sequence).name} ({rec.frames_used} frames)")
    return rec
