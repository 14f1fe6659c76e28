"""Render one simulated B-mode frame to PNG: the core of ``sonoflow simulate frame``."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from simrig.patient import Patient
from simrig.ultrasound import ProbeGeometry, probe_pose, render_frame, scan_convert


def _write_png(path: Path, image: NDArray[np.uint8]) -> None:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write PNG to {path}")


def render_to_png(
    seed: int, position_mm: float, orientation: str, force_n: float, out: Path, mask_out: Path | None
) -> None:
    """Render subject ``seed`` with the probe ``position_mm`` cranial of the sacrum.

    ``orientation`` is ``transverse`` (the L8-3 in its linear mode, seed Datasets I-II) or
    ``paramedian_sagittal`` (its trapezoidal mode over the facets, Dataset III).  The image is
    scan converted to square pixels; ``mask_out`` gets the visible-bone mask (0/255) on the
    same grid.
    """
    patient = Patient.from_seed(seed)
    transverse = orientation.replace("-", "_").lower() == "transverse"
    probe = ProbeGeometry.linear() if transverse else ProbeGeometry.trapezoidal()
    pose = probe_pose(patient, position_mm / 1000.0, orientation)
    frame = render_frame(patient, pose, probe, force_n=force_n)
    _write_png(Path(out), scan_convert(frame.bmode, probe))
    if mask_out is not None:
        mask = frame.bone_mask.astype(np.uint8) * np.uint8(255)
        _write_png(Path(mask_out), scan_convert(mask, probe, nearest=True))
