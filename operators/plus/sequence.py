"""Readers for PLUS's tracked sequences and device-set configs, with no PLUS or ITK installed.

A sequence is a MetaImage (``.igs.mha``/``.mha``): a text header, ``ElementDataFile = LOCAL``, then
the frames (zlib when ``CompressedData = True``). Per frame ``i`` the header holds
``Seq_Frame<i:04d>_<From>To<To>Transform`` (row-major 4x4, mm), its ``...TransformStatus`` and
``Seq_Frame<i:04d>_Timestamp`` (s). A pixel goes to the reference frame as
``inv(ReferenceToTracker) @ ProbeToTracker @ ImageToProbe @ [col, row, 0, 1]``, ImageToProbe (which
holds the pixel spacing) coming from the config.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
_DTYPES = {"MET_UCHAR": np.uint8, "MET_CHAR": np.int8, "MET_USHORT": np.uint16, "MET_SHORT": np.int16,
           "MET_FLOAT": np.float32}
_FRAME_KEY = re.compile(r"^Seq_Frame(\d+)_(.+)$")


class PlusFormatError(ValueError):
    """A file that is not the PLUS sequence or config it claims to be."""


@dataclass(frozen=True)
class TrackedSequence:
    """Frames ``(n, rows, cols)`` with per-frame transforms ``name -> (n, 4, 4)`` (mm; NaN where the
    frame has none), their validity ``name -> (n,) bool`` and timestamps (s)."""

    frames: NDArray[np.generic]
    timestamps_s: F64
    transforms: dict[str, F64]
    valid: dict[str, NDArray[np.bool_]]
    orientation: str = "MF"
    header: dict[str, str] = field(default_factory=dict)

    def transform(self, name: str) -> tuple[F64, NDArray[np.bool_]]:
        """``name`` (e.g. ``ProbeToTracker``) for every frame and where it is valid."""
        if name not in self.transforms:
            raise KeyError(f"sequence has no {name} transform (it has {', '.join(sorted(self.transforms))})")
        return self.transforms[name], self.valid[name]

    def probe_to_reference(self, reference: str = "Reference",
                           tracker: str = "Tracker") -> tuple[F64, NDArray[np.bool_]]:
        """ProbeToReference per frame: stored directly, or ``inv(ReferenceToTracker) @ ProbeToTracker``."""
        if f"ProbeTo{reference}" in self.transforms:
            return self.transform(f"ProbeTo{reference}")
        probe, ok_p = self.transform(f"ProbeTo{tracker}")
        ref, ok_r = self.transform(f"{reference}To{tracker}")
        ok = ok_p & ok_r
        out = np.full_like(probe, np.nan)
        out[ok] = np.linalg.inv(ref[ok]) @ probe[ok]
        return out, ok


def read_metaimage(path: Path | str) -> tuple[dict[str, str], NDArray[np.generic]]:
    """Header fields and voxels ``(frames, rows, cols)`` of a MetaImage with local data."""
    raw = Path(path).read_bytes()
    marker = b"ElementDataFile = LOCAL"
    at = raw.find(marker)
    if at < 0:
        raise PlusFormatError(f"{path}: no 'ElementDataFile = LOCAL' (only single-file MetaImages are read)")
    end = raw.index(b"\n", at) + 1
    header: dict[str, str] = {}
    for line in raw[:end].decode("latin-1").splitlines():
        key, sep, value = line.partition("=")
        if sep:
            header[key.strip()] = value.strip()
    dtype = _DTYPES.get(header.get("ElementType", ""))
    if dtype is None:
        raise PlusFormatError(f"{path}: ElementType {header.get('ElementType')!r} not read ({', '.join(_DTYPES)})")
    dims = [int(v) for v in header["DimSize"].split()]
    if int(header.get("ElementNumberOfChannels", "1")) != 1:
        raise PlusFormatError(f"{path}: only single-channel images are read")
    data = raw[end:]
    if header.get("CompressedData", "False").lower() == "true":
        data = zlib.decompress(data)
    cols, rows = dims[0], dims[1]
    frames = dims[2] if len(dims) > 2 else 1
    count = cols * rows * frames
    if len(data) < count * np.dtype(dtype).itemsize:
        raise PlusFormatError(f"{path}: {len(data)} bytes of voxels, {cols}x{rows}x{frames} needs more")
    big = header.get("BinaryDataByteOrderMSB", "False").lower() == "true"
    arr = np.frombuffer(data, dtype=np.dtype(dtype).newbyteorder(">" if big else "<"), count=count)
    return header, arr.reshape(frames, rows, cols)


def read_sequence(path: Path | str) -> TrackedSequence:
    """A PLUS tracked sequence: frames, every per-frame transform with its status, timestamps."""
    header, frames = read_metaimage(path)
    n = frames.shape[0]
    raw: dict[str, dict[int, str]] = {}
    for key, value in header.items():
        m = _FRAME_KEY.match(key)
        if m:
            raw.setdefault(m.group(2), {})[int(m.group(1))] = value
    transforms: dict[str, F64] = {}
    valid: dict[str, NDArray[np.bool_]] = {}
    for name, per_frame in raw.items():
        if not name.endswith("Transform"):
            continue
        mats = np.full((n, 4, 4), np.nan)
        ok = np.zeros(n, bool)
        status = raw.get(name + "Status", {})
        for i, text in per_frame.items():
            if i >= n:
                continue
            vals = np.array(text.split(), dtype=np.float64)
            if vals.size != 16:
                raise PlusFormatError(f"{path}: frame {i} {name} has {vals.size} numbers, not 16")
            mats[i] = vals.reshape(4, 4)
            ok[i] = status.get(i, "OK").upper() == "OK" and bool(np.isfinite(vals).all())
        transforms[name[: -len("Transform")]] = mats
        valid[name[: -len("Transform")]] = ok
    stamps = np.full(n, np.nan)
    for i, text in raw.get("Timestamp", {}).items():
        if i < n:
            stamps[i] = float(text)
    return TrackedSequence(frames, stamps, transforms, valid, header.get("UltrasoundImageOrientation", "MF"), header)


@dataclass(frozen=True)
class ReconstructionSettings:
    """PLUS's ``VolumeReconstruction`` element (what we honour of it)."""

    output_spacing_mm: tuple[float, float, float] = (1.0, 1.0, 1.0)
    output_origin_mm: tuple[float, float, float] | None = None
    output_extent: tuple[int, int, int, int, int, int] | None = None
    clip_origin_px: tuple[int, int] = (0, 0)
    clip_size_px: tuple[int, int] | None = None
    interpolation: str = "NEAREST_NEIGHBOR"  # or LINEAR
    compounding: str = "MEAN"  # MEAN, MAXIMUM, LATEST
    fill_holes: bool = False
    stick_length_limit_vox: int = 9  # the first STICK HoleFillingElement's StickLengthLimit
    reference: str = "Reference"


@dataclass(frozen=True)
class PlusConfig:
    """The transforms of ``CoordinateDefinitions`` (``From`` -> ``To`` 4x4, mm) and the reconstruction."""

    transforms: dict[tuple[str, str], F64]
    reconstruction: ReconstructionSettings

    @property
    def image_to_probe(self) -> F64:
        """ImageToProbe: the calibration, pixels (col, row) to probe mm; holds the pixel spacing."""
        try:
            return self.transforms[("Image", "Probe")]
        except KeyError:
            raise PlusFormatError("config has no Image -> Probe transform (the probe calibration)") from None


def _floats(text: str | None, n: int) -> tuple[float, ...] | None:
    if text is None:
        return None
    vals = tuple(float(v) for v in text.split())
    if len(vals) != n:
        raise PlusFormatError(f"expected {n} numbers, got {text!r}")
    return vals


def read_config(path: Path | str) -> PlusConfig:
    """A PLUS device-set config: its coordinate definitions and VolumeReconstruction settings."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise PlusFormatError(f"{path}: not XML ({exc})") from None
    transforms: dict[tuple[str, str], F64] = {}
    for t in root.iter("Transform"):
        if t.get("From") and t.get("To") and t.get("Matrix"):
            transforms[(t.get("From", ""), t.get("To", ""))] = np.array(
                t.get("Matrix", "").split(), dtype=np.float64).reshape(4, 4)
    vr = next(root.iter("VolumeReconstruction"), None)
    if vr is None:
        return PlusConfig(transforms, ReconstructionSettings())
    spacing = _floats(vr.get("OutputSpacing"), 3) or (1.0, 1.0, 1.0)
    extent = _floats(vr.get("OutputExtent"), 6)
    clip_o = _floats(vr.get("ClipRectangleOrigin"), 2) or (0, 0)
    clip_s = _floats(vr.get("ClipRectangleSize"), 2)
    origin = _floats(vr.get("OutputOrigin"), 3)
    settings = ReconstructionSettings(
        output_spacing_mm=(spacing[0], spacing[1], spacing[2]),
        output_origin_mm=(origin[0], origin[1], origin[2]) if origin else None,
        output_extent=tuple(int(v) for v in extent) if extent else None,  # type: ignore[arg-type]
        clip_origin_px=(int(clip_o[0]), int(clip_o[1])),
        clip_size_px=(int(clip_s[0]), int(clip_s[1])) if clip_s else None,
        interpolation=vr.get("Interpolation", "NEAREST_NEIGHBOR").upper(),
        compounding=vr.get("CompoundingMode", "MEAN").upper() if vr.get("CompoundingMode") else
        ("MEAN" if vr.get("Compounding", "ON").upper() == "ON" else "LATEST"),
        fill_holes=vr.get("FillHoles", "OFF").upper() == "ON",
        stick_length_limit_vox=next((int(e.get("StickLengthLimit", "9")) for e in vr.iter("HoleFillingElement")
                                     if e.get("Type", "").upper() == "STICK"), 9),
        reference=vr.get("ReferenceCoordinateFrame", "Reference"),
    )
    return PlusConfig(transforms, settings)
