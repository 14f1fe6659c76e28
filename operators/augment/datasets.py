"""Data for the Table 7.2 experiment (seed ch. 7.3): rig spine frames with bone masks and bone /
no-bone labels, a shifted rig set, and PyMUST (SIMUS) phantoms from an independent simulator.

**Rig sets.** Transverse frames along the spine of ``Patient.from_seed(seed)`` rendered in-process by
``simrig.ultrasound.render_frame`` (no robot): probe on the skin at ``probe_pose(patient, y_m)``, the
subject's session settings and receiver noise drawn as the flow's emulator draws them
(``benchmarks/bench_rig_baselines.py::frames_of``), a force per frame. Positions run from 10 mm
caudal of S1 to the end of L1's spinous process, evenly spaced with a seeded jitter of +-0.4 of the
spacing. The classification label is the emulator's ``vertebra_present`` (a spinous process or the
sacral crest under the probe centre), the rig's version of the seed's "bone / no bone": the rig's
mask has laminae or transverse processes in nearly every transverse frame, so "any bone pixel"
would label almost every frame 1. The segmentation mask is the emulator's visible-bone label.

- ``train`` subjects (the 5-fold pool): BMI 20-25 (the seed's cohort, ch. 7.3.3), force 6-14 N, the
  emulator's session ranges (gain +-6 dB, dynamic range 50-72 dB), 10 MHz, 70 mm.
- ``shifted`` subjects (never trained on): BMI 30-36, and alternately condition A (2 N, 50 mm,
  7 MHz, gain -9 dB, dynamic range 45 dB) or B (20 N, 90 mm, 5 MHz, gain +9 dB, dynamic range
  78 dB): every knob outside the training range.

**Size.** Frames are stored resized from the emulator's 512 x 256 (70 mm x 38 mm, 0.137 x 0.148 mm)
to ``rows x cols`` = 2:1 (default 96 x 48: 0.73 x 0.79 mm, still near-isotropic, so rotation, shear
and the deformation's lateral Gaussian act as on the frame). Why this small: on this machine (2 shared
cores) a U-Net step costs about 70 ms and a DenseNet121 step about 120 ms per 96 x 48 image; 128 x 64
doubles that. The image is area-averaged; the mask marks a pixel bone when at least a quarter of it
is bone, so the 0.6 mm bone label stays a continuous line one or two pixels thick and is never lost.

**PyMUST phantoms** (``pymust``, LGPL-3, a port of MUST's SIMUS: linear acoustics, a different
transducer model, beamformer and speckle from ours): transverse lumbar-like scenes 38 mm x 70 mm on
its L11-5v (7.6 MHz, 128 elements), one plane wave, delay-and-sum on a 256 x 128 grid, 50 dB log
compression. ``vertebra`` scenes have a spinous tip arc (depth 15-30 mm) and laminae sloping down
laterally; ``gap`` scenes have no tip, deeper lamina segments and a deep arc. Tissue scatterers: a
fat layer, a fascia, muscle; none below a bone surface (bone blocks the beam: its shadow). The mask
is the bone surface and 0.6 mm below it, as the rig's. Label 1 for ``vertebra``, 0 for ``gap``.

Every file is written with fixed zip timestamps, so the same seed gives the same bytes; files are
cached under ``datasets/augment/`` and reused when their key (settings) matches.
"""

from __future__ import annotations

import hashlib
import io
import json
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

UInt8Array = NDArray[np.uint8]
FloatArray = NDArray[np.float64]

CACHE_ROOT = Path("datasets") / "augment"
FORMAT_VERSION = 1
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
MASK_AREA_FRACTION = 0.25
"""A resized pixel is bone when at least this share of it is bone (keeps a thin label continuous)."""
BONE_LABEL_DEPTH_M = 0.0006
"""The rig's visible-bone label thickness (``ProbeGeometry.bone_label_thickness_m``), used for PyMUST too."""


class DatasetError(ValueError):
    """A cached file that is missing, malformed or of another format; or a bad setting."""


# --------------------------------------------------------------------------- sets in memory


@dataclass
class FrameSet:
    """Frames of one source, resized to the training size; ``subject`` groups them for the folds."""

    name: str
    images: UInt8Array  # (n, rows, cols)
    masks: UInt8Array  # (n, rows, cols) 0/1
    labels: UInt8Array  # (n,) 1 = bone (spinous process / sacral crest) under the probe centre
    subject: NDArray[np.int64]  # (n,)
    spacing_mm: FloatArray  # (n, 2) row, column pixel size in mm
    info: list[dict[str, Any]] = field(default_factory=list)  # one per subject / phantom

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def take(self, index: NDArray[np.int64] | Sequence[int], name: str | None = None) -> FrameSet:
        idx = np.asarray(index, dtype=np.int64)
        return FrameSet(name or self.name, self.images[idx], self.masks[idx], self.labels[idx], self.subject[idx],
                        self.spacing_mm[idx], self.info)

    def of_subjects(self, subjects: Sequence[int], name: str | None = None) -> FrameSet:
        return self.take(np.flatnonzero(np.isin(self.subject, np.asarray(subjects))), name)

    def with_bone(self) -> FrameSet:
        """The frames whose mask has a bone pixel (the segmentation set, as the seed's ch. 7.3.2)."""
        return self.take(np.flatnonzero(self.masks.reshape(len(self), -1).any(axis=1)))

    @staticmethod
    def concat(name: str, parts: Sequence[FrameSet]) -> FrameSet:
        if not parts:
            raise DatasetError(f"{name}: no frames")
        return FrameSet(name, np.concatenate([p.images for p in parts]), np.concatenate([p.masks for p in parts]),
                        np.concatenate([p.labels for p in parts]), np.concatenate([p.subject for p in parts]),
                        np.concatenate([p.spacing_mm for p in parts]), [i for p in parts for i in p.info])


# --------------------------------------------------------------------------- resizing


def resize_pair(image: NDArray[Any], mask: NDArray[Any], rows: int, cols: int) -> tuple[UInt8Array, UInt8Array]:
    """Image area-averaged to ``rows x cols`` (uint8); mask bone where >= MASK_AREA_FRACTION of the
    pixel was bone."""
    if image.ndim != 2 or mask.shape != image.shape:
        raise DatasetError(f"resize_pair: need a 2-D image and a mask of its shape, got {image.shape}, {mask.shape}")
    img = cv2.resize(np.ascontiguousarray(image), (cols, rows), interpolation=cv2.INTER_AREA)
    frac = cv2.resize((np.asarray(mask) > 0).astype(np.float32), (cols, rows), interpolation=cv2.INTER_AREA)
    return np.asarray(np.clip(np.rint(img), 0, 255), np.uint8), (frac >= MASK_AREA_FRACTION - 1e-6).astype(np.uint8)


# --------------------------------------------------------------------------- deterministic files


def write_npz(path: Path, arrays: dict[str, NDArray[Any]], meta: dict[str, Any]) -> None:
    """An ``.npz`` (readable by ``np.load``) with fixed timestamps and order: same arrays, same bytes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        items = dict(arrays)
        items["meta_json"] = np.array(json.dumps(meta, sort_keys=True))
        for key in sorted(items):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(items[key]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())
    tmp.replace(path)


def read_npz(path: Path, key: dict[str, Any]) -> tuple[dict[str, NDArray[Any]], dict[str, Any]] | None:
    """The arrays and meta of ``path`` if it exists and was made with ``key``; None otherwise."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise DatasetError(f"{path}: not a readable dataset file ({exc}); delete it to regenerate") from exc
    meta = json.loads(str(arrays.pop("meta_json")))
    return (arrays, meta) if meta.get("key") == key else None


def _json_key(key: dict[str, Any]) -> dict[str, Any]:
    """The key as it reads back from JSON (tuples become lists), so a cached key compares equal."""
    out: dict[str, Any] = json.loads(json.dumps(key, sort_keys=True))
    return out


def key_digest(key: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:10]


# --------------------------------------------------------------------------- rig


@dataclass(frozen=True)
class RigCondition:
    """How a subject is scanned. ``None`` keeps the emulator's per-session draw (or its default)."""

    name: str = "train"
    bmi: tuple[float, float] = (20.0, 25.0)
    force_n: tuple[float, float] = (6.0, 14.0)
    gain_db: float | None = None
    dynamic_range_db: float | None = None
    frequency_hz: float | None = None
    depth_m: float | None = None


TRAIN_CONDITION = RigCondition()
SHIFTED_CONDITIONS = (
    RigCondition("shifted-A", bmi=(30.0, 36.0), force_n=(2.0, 2.0), gain_db=-9.0, dynamic_range_db=45.0,
                 frequency_hz=7e6, depth_m=0.050),
    RigCondition("shifted-B", bmi=(30.0, 36.0), force_n=(20.0, 20.0), gain_db=9.0, dynamic_range_db=78.0,
                 frequency_hz=5e6, depth_m=0.090),
)


def _rng(seed: int, *tags: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed % 2**63, *tags]))


def render_rig_subject(seed: int, n_frames: int, condition: RigCondition, rows: int, cols: int
                       ) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """One subject's frames (resized), labels and settings; every draw from ``seed``."""
    from simrig.patient import Patient
    from simrig.ultrasound import ProbeGeometry, draw_session_settings, probe_pose, render_frame

    if n_frames < 1:
        raise DatasetError(f"subject {seed}: n_frames={n_frames} must be >= 1")
    knobs = _rng(seed, 0xA06)
    bmi = float(knobs.uniform(*condition.bmi))
    patient = Patient.from_seed(seed, bmi=bmi)
    session_rng = _rng(seed, 0, 0x5E55)  # as UsEmulator.setup draws it (frames_of)
    probe = draw_session_settings(ProbeGeometry.linear(), session_rng)
    overrides: dict[str, float] = {}
    if condition.gain_db is not None:
        overrides["gain_db"] = condition.gain_db
    if condition.dynamic_range_db is not None:
        overrides["dynamic_range_db"] = condition.dynamic_range_db
    if condition.frequency_hz is not None:
        overrides["center_frequency_hz"] = condition.frequency_hz
    if condition.depth_m is not None:
        overrides["depth_m"] = condition.depth_m
    probe = replace(probe, **overrides)  # type: ignore[arg-type]
    noise_rng = _rng(seed, 0x4015E)
    sacrum, l1 = patient.vertebrae[0], patient.vertebrae[5]
    y_lo, y_hi = sacrum.spinous_y_m - 0.010, l1.spinous_y_m + l1.spinous_half_length_m
    step = (y_hi - y_lo) / n_frames
    ys = y_lo + step * (np.arange(n_frames) + 0.5 + knobs.uniform(-0.4, 0.4, n_frames))
    forces = knobs.uniform(*condition.force_n, n_frames)
    images = np.empty((n_frames, rows, cols), np.uint8)
    masks = np.empty((n_frames, rows, cols), np.uint8)
    labels = np.empty(n_frames, np.uint8)
    levels = []
    for k, (y, f) in enumerate(zip(ys, forces, strict=True)):
        frame = render_frame(patient, probe_pose(patient, float(y), "transverse"), probe, force_n=float(f),
                             noise_rng=noise_rng)
        images[k], masks[k] = resize_pair(frame.bmode, frame.bone_mask, rows, cols)
        labels[k] = 1 if frame.vertebra_present else 0
        levels.append(frame.level or "")
    spacing = (1e3 * probe.depth_m / rows, 1e3 * probe.aperture_m / cols)
    info = {"subject": seed, "condition": condition.name, "bmi": round(bmi, 3),
            "gain_db": round(probe.gain_db, 3), "dynamic_range_db": round(probe.dynamic_range_db, 3),
            "frequency_mhz": probe.center_frequency_hz / 1e6, "depth_mm": 1e3 * probe.depth_m,
            "force_n": [round(float(forces.min()), 2), round(float(forces.max()), 2)],
            "frames": n_frames, "bone_frames": int(labels.sum())}
    arrays: dict[str, NDArray[Any]] = {"images": images, "masks": masks, "labels": labels, "y_m": ys,
                                       "force_n": forces, "levels": np.array(levels),
                                       "spacing_mm": np.array(spacing)}
    return arrays, info


def rig_subject(seed: int, n_frames: int, condition: RigCondition, rows: int, cols: int,
                cache: Path | None = CACHE_ROOT) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """``render_rig_subject``, read from / written to ``cache`` (None: no cache)."""
    key = _json_key({"kind": "rig", "version": FORMAT_VERSION, "seed": seed, "frames": n_frames, "rows": rows,
                     "cols": cols, "condition": asdict(condition)})
    path = None if cache is None else cache / "rig" / f"{condition.name}-s{seed}-{key_digest(key)}.npz"
    if path is not None:
        hit = read_npz(path, key)
        if hit is not None:
            return hit[0], hit[1]["info"]
    arrays, info = render_rig_subject(seed, n_frames, condition, rows, cols)
    if path is not None:
        write_npz(path, arrays, {"key": key, "info": info})
    return arrays, info


def rig_set(name: str, seeds: Sequence[int], n_frames: int, conditions: Sequence[RigCondition], rows: int,
            cols: int, cache: Path | None = CACHE_ROOT, log: Callable[[str], None] | None = None) -> FrameSet:
    """Subjects ``seeds``, subject ``k`` scanned under ``conditions[k % len(conditions)]``."""
    parts = []
    for k, seed in enumerate(seeds):
        t0 = time.process_time()
        arrays, info = rig_subject(int(seed), n_frames, conditions[k % len(conditions)], rows, cols, cache)
        if log is not None:
            log(f"{name}: subject {seed} ({info['condition']}, BMI {info['bmi']:.1f}): {info['frames']} frames, "
                f"{info['bone_frames']} with a spinous process ({time.process_time() - t0:.1f} s CPU)")
        n = arrays["images"].shape[0]
        parts.append(FrameSet(name, arrays["images"], arrays["masks"], arrays["labels"],
                              np.full(n, int(seed), np.int64), np.tile(arrays["spacing_mm"], (n, 1)), [info]))
    return FrameSet.concat(name, parts)


# --------------------------------------------------------------------------- PyMUST


@dataclass(frozen=True)
class PhantomSpec:
    """A PyMUST scene: ``scatterers_per_cm2`` sets speckle density and, with the depth, the cost."""

    seed: int
    kind: str  # "vertebra" | "gap"
    width_m: float = 0.0384  # the L11-5v aperture
    depth_m: float = 0.070
    grid_rows: int = 256
    grid_cols: int = 128
    scatterers_per_cm2: float = 120.0
    dynamic_range_db: float = 50.0


def phantom_surfaces(spec: PhantomSpec, rng: np.random.Generator) -> list[tuple[FloatArray, FloatArray]]:
    """Bone top surfaces as (x_m, z_m) polylines, sorted by x: the lumbar-like anatomy of one scene."""
    half = spec.width_m / 2
    tip_z = rng.uniform(0.015, 0.030)
    tip_w = rng.uniform(0.0025, 0.0040)
    lam_drop = rng.uniform(0.008, 0.014)
    slope = rng.uniform(0.15, 0.45)
    shift = rng.uniform(-0.003, 0.003)
    out = []
    if spec.kind == "vertebra":
        x = np.linspace(-tip_w, tip_w, 200)
        out.append((x + shift, tip_z + 0.6 * tip_w * (x / tip_w) ** 2))
        for side in (-1.0, 1.0):
            a = np.linspace(tip_w + 0.0015, half + 0.004, 400)
            z = tip_z + lam_drop + slope * (a - tip_w)
            xs = side * a + shift
            out.append((xs[::int(side)], z[::int(side)]))
    elif spec.kind == "gap":
        for side in (-1.0, 1.0):
            a = np.linspace(rng.uniform(0.005, 0.008), half + 0.004, 300)
            z = tip_z + lam_drop + rng.uniform(0.004, 0.008) + slope * (a - a[0])
            xs = side * a + shift
            out.append((xs[::int(side)], z[::int(side)]))
        body_w = rng.uniform(0.004, 0.007)
        x = np.linspace(-body_w, body_w, 200)
        out.append((x + shift, tip_z + rng.uniform(0.022, 0.032) + 0.3 * body_w * (x / body_w) ** 2))
    else:
        raise DatasetError(f"phantom {spec.seed}: kind {spec.kind!r} is not 'vertebra' or 'gap'")
    return out


def _bone_depth_at(x: FloatArray, surfaces: list[tuple[FloatArray, FloatArray]]) -> FloatArray:
    """Shallowest bone surface depth above each x (inf where none)."""
    depth = np.full(x.shape, np.inf)
    for xs, zs in surfaces:
        inside = (x >= xs.min()) & (x <= xs.max())
        depth[inside] = np.minimum(depth[inside], np.interp(x[inside], xs, zs))
    return depth


def phantom_scatterers(spec: PhantomSpec, rng: np.random.Generator,
                       surfaces: list[tuple[FloatArray, FloatArray]]) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Tissue and bone scatterers (x, z, reflection coefficient); none below a bone surface."""
    half = spec.width_m / 2
    n = int(spec.scatterers_per_cm2 * (spec.width_m * 100) * (spec.depth_m * 100))
    x = rng.uniform(-half, half, n)
    z = rng.uniform(0.0005, spec.depth_m, n)
    fat = rng.uniform(0.004, 0.012)
    rc = rng.standard_normal(n) * np.where(z < fat, 0.45, 1.0)
    fascia = np.abs(z - fat - 0.0004 * np.sin(x / 0.004)) < 0.0003
    rc[fascia] *= 3.0
    keep = z < _bone_depth_at(x, surfaces)
    xb, zb, rb = [], [], []
    strength = rng.uniform(3.0, 6.0)
    for xs, zs in surfaces:
        length = float(np.sum(np.hypot(np.diff(xs), np.diff(zs))))
        m = max(int(length / 1e-4), 2)  # a point every 0.1 mm (half a wavelength at 7.6 MHz)
        s = np.linspace(0.0, 1.0, m)
        px = np.interp(s, np.linspace(0, 1, xs.size), xs)
        pz = np.interp(s, np.linspace(0, 1, zs.size), zs) + rng.normal(0.0, 3e-5, m)
        taper = np.clip(np.minimum(s, 1 - s) * length / 1e-3, 0.0, 1.0)  # soft ends: no edge waves
        xb.append(px)
        zb.append(pz)
        rb.append(strength * taper * (1.0 + 0.25 * rng.standard_normal(m)))
    return (np.concatenate([x[keep], *xb]), np.concatenate([z[keep], *zb]), np.concatenate([rc[keep], *rb]))


def phantom_mask(spec: PhantomSpec, surfaces: list[tuple[FloatArray, FloatArray]]) -> UInt8Array:
    """Bone surface and BONE_LABEL_DEPTH_M below it on the beamforming grid (the visible bone)."""
    xg = np.linspace(-spec.width_m / 2, spec.width_m / 2, spec.grid_cols)
    zg = np.linspace(0.0, spec.depth_m, spec.grid_rows)
    top = _bone_depth_at(xg, surfaces)
    dz = zg[1] - zg[0]
    mask = (zg[:, None] >= top[None, :] - dz / 2) & (zg[:, None] <= top[None, :] + max(BONE_LABEL_DEPTH_M, dz))
    return mask.astype(np.uint8)


def simulate_phantom(spec: PhantomSpec) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """B-mode (uint8, grid_rows x grid_cols), mask and label of one PyMUST scene."""
    import logging

    import pymust

    rng = _rng(spec.seed, 0x9A57)
    surfaces = phantom_surfaces(spec, rng)
    x, z, rc = phantom_scatterers(spec, rng, surfaces)
    param = pymust.getparam("L11-5v")
    param.fs = 4 * param.fc
    param.fnumber = 1.5  # receive aperture grows with depth: no full-aperture side lobes near the face
    tx = pymust.txdelay(param, 0)  # one plane wave at 0 degrees
    opt = pymust.utils.Options()
    opt.dBThresh = -40
    logger = logging.getLogger()
    level = logger.level
    logger.setLevel(logging.ERROR)  # pymust logs a warning per call about defaults it fills in
    try:
        rf, _ = pymust.simus(x, z, rc, tx, param, opt)
        iq = pymust.rf2iq(rf, param)
        xi, zi = np.meshgrid(np.linspace(-spec.width_m / 2, spec.width_m / 2, spec.grid_cols),
                             np.linspace(0.0005, spec.depth_m, spec.grid_rows))
        das = pymust.dasmtx(iq, xi, zi, tx, param)
        iqb = (das @ iq.flatten(order="F")).reshape(xi.shape, order="F")
        bmode = np.asarray(pymust.bmode(iqb, spec.dynamic_range_db), np.uint8)
    finally:
        logger.setLevel(level)
    mask = phantom_mask(spec, surfaces)
    info = {"seed": spec.seed, "kind": spec.kind, "scatterers": int(x.size), "probe": "L11-5v",
            "frequency_mhz": float(param.fc) / 1e6, "depth_mm": 1e3 * spec.depth_m}
    label = np.array(1 if spec.kind == "vertebra" else 0, np.uint8)
    return {"bmode": bmode, "mask": mask, "label": label}, info


def pymust_available() -> bool:
    try:
        import pymust  # noqa: F401
    except ImportError:
        return False
    return True


def phantom_specs(n: int, **overrides: Any) -> list[PhantomSpec]:
    """``n`` scenes, alternating vertebra / gap, seeds 0..n-1: a smaller set is a prefix of a larger."""
    return [PhantomSpec(k, "vertebra" if k % 2 == 0 else "gap", **overrides) for k in range(n)]


def phantom(spec: PhantomSpec, cache: Path | None = CACHE_ROOT) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    key = _json_key({"kind": "pymust", "version": FORMAT_VERSION, **asdict(spec)})
    path = None if cache is None else cache / "pymust" / f"{spec.kind}-s{spec.seed}-{key_digest(key)}.npz"
    if path is not None:
        hit = read_npz(path, key)
        if hit is not None:
            return hit[0], hit[1]["info"]
    t0 = time.process_time()
    arrays, info = simulate_phantom(spec)
    if path is not None:
        write_npz(path, arrays, {"key": key, "info": info})  # no timing in the file: same seed, same bytes
    return arrays, {**info, "cpu_s": round(time.process_time() - t0, 2)}


def pymust_set(specs: Sequence[PhantomSpec], rows: int, cols: int, cache: Path | None = CACHE_ROOT,
               log: Callable[[str], None] | None = None) -> FrameSet:
    images, masks, labels, infos = [], [], [], []
    for spec in specs:
        arrays, info = phantom(spec, cache)
        if log is not None:
            how = f"simulated in {info['cpu_s']:.1f} s CPU" if "cpu_s" in info else "from the cache"
            log(f"pymust: phantom {spec.seed} ({spec.kind}, {info['scatterers']} scatterers): {how}")
        img, msk = resize_pair(arrays["bmode"], arrays["mask"], rows, cols)
        images.append(img)
        masks.append(msk)
        labels.append(int(arrays["label"]))
        infos.append(info)
    n = len(specs)
    spacing = np.array([[1e3 * s.depth_m / rows, 1e3 * s.width_m / cols] for s in specs]).reshape(n, 2)
    return FrameSet("pymust", np.stack(images) if n else np.zeros((0, rows, cols), np.uint8),
                    np.stack(masks) if n else np.zeros((0, rows, cols), np.uint8), np.array(labels, np.uint8),
                    np.arange(n, dtype=np.int64), spacing, infos)


def subject_seeds(base: int, n: int) -> list[int]:
    """Subject seeds of a set: ``base``, ``base + 1``, ...; sets use disjoint bases."""
    return [base + k for k in range(n)]

