"""NRRD output of a compounded volume, in 3D Slicer's conventions.

The array is indexed ``[i, j, k]`` with ``i`` fastest on disk (pynrrd's Fortran order), so NRRD's
``sizes`` are ``grid.shape`` and ``space directions`` the grid's axes in mm. ``space`` says which
anatomical frame the coordinates are in: PLUS's reference frame is written as
``left-posterior-superior`` unchanged, the frame ITK and Slicer read PLUS's MetaImage volumes in,
so our volume overlays in Slicer with the one PLUS reconstructs from the same sequence.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from operators.compounding.core import VolumeGrid

SPACES = ("left-posterior-superior", "right-anterior-superior")


def write_nrrd(path: Path | str, volume: NDArray[np.generic], grid: VolumeGrid,
               space: str = "left-posterior-superior", content: str = "sonoflow compounded volume") -> Path:
    """Write ``volume`` (``grid.shape``) as a gzip NRRD with its origin and space directions."""
    import nrrd

    if space not in SPACES:
        raise ValueError(f"space must be one of {SPACES}, got {space!r}")
    vol = np.asarray(volume)
    if vol.shape != grid.shape:
        raise ValueError(f"volume {vol.shape} does not match the grid {grid.shape}")
    header = {
        "space": space,
        "space directions": np.diag(np.asarray(grid.spacing_mm, dtype=np.float64)),
        "space origin": np.asarray(grid.origin_mm, dtype=np.float64),
        "kinds": ["domain", "domain", "domain"],
        "space units": ["mm", "mm", "mm"],
        "encoding": "gzip",
        "content": content,
    }
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    nrrd.write(str(out), np.asfortranarray(vol), header, index_order="F")
    return out


def read_nrrd(path: Path | str) -> tuple[NDArray[np.generic], VolumeGrid, str]:
    """A volume written by ``write_nrrd`` (axis-aligned): voxels ``[i, j, k]``, its grid, its space."""
    import nrrd

    data, header = nrrd.read(str(path), index_order="F")
    directions = np.asarray(header["space directions"], dtype=np.float64)
    if not np.allclose(directions, np.diag(np.diag(directions))):
        raise ValueError(f"{path}: space directions are not axis-aligned")
    grid = VolumeGrid(tuple(float(v) for v in header["space origin"]),  # type: ignore[arg-type]
                      tuple(float(v) for v in np.diag(directions)),  # type: ignore[arg-type]
                      tuple(int(v) for v in data.shape))  # type: ignore[arg-type]
    return data, grid, str(header.get("space", ""))
