"""A simulated Dataset III (seed ch. 6.2.4, 6.2.8): paramedian-sagittal sweeps over the facet joints.

The seed swept each subject's spine with the L8-3 in its steered trapezoidal mode, paramedian
sagittal, at 2 N and 5 mm/s, and labelled every frame facet / no facet.  Here, per subject, per
joint (L5-S1 .. L1-L2: five per subject as the seed's evaluation) and per side (left, then right),
one sweep along the spine over that joint, as the guidance pipeline makes it after the level count:

- the sweep is centred where the robot expects the joint with no image: the upper vertebra's
  spinous tip as the level count found it (the true tip plus a seeded count error, sd
  ``count_error_sd_m``, 3 mm: the rig's fusion localised levels to 3.1 mm) plus the population's
  mean tip-to-joint offset for that joint; the image plane lies at the population's mean facet
  distance from the midline (:func:`reference_table`, from 32 reference subjects that are never in
  a dataset).  That centre is also the evaluation's no-image baseline.
- the pose of each frame is the commanded trajectory (``simrig.ultrasound.probe_pose``: face on the
  skin, beam along the skin normal, array along the spine) at ``speed_mps``; frames come at the
  seed's 13 Hz and are rendered by ``simrig.ultrasound.render_frame`` at ``force_n`` with the
  trapezoidal geometry, a session's scanner settings and receiver noise, as ``UsEmulator`` draws
  them (session = sweep index).  The robot's physics is left out: at 2 N the impedance controller
  tracks such a slow sweep to a fraction of a millimetre, and rendering is already the cost.

What makes a frame "facet" (:func:`frame_labels`): a facet joint centre of the subject (the
midpoint of the superior and inferior articular processes that form it, :func:`joint_centres`)
lies within ``label_half_window_m`` (5 mm, the seed's tolerance for an injection) of the probe's
central beam plane along the array, within ``slice_tolerance_m`` of the image plane (8 mm: the
articular processes reach about 6 mm across it at the lumbar facet angles, and a plane 7 mm off the
joint still meets them under the central beam; the plane sits at the population's mean facet
distance, which misses a subject's joint by up to 7 mm), and inside the display depth.

Frames are stored resized to ``size`` x ``size`` (:func:`operators.levels.dataset.resize_frame`),
rows = depth, columns = scanlines from caudal to cranial; the visible-bone mask on the same grid
(a cell is bone when any of its samples is).

File format (``subject-SEED.npz``, fixed zip timestamps: :func:`operators.levels.dataset.write_npz`):

- ``sweeps``: names (str array), ``JOINT_SIDE`` e.g. ``L4-L5_left``;
- ``ground_truth_json``: ``Patient.ground_truth()`` plus ``facet_centres`` (name, side,
  ``position_m`` in the patient frame) as JSON;
- per sweep ``NAME/KEY``: ``frames`` (n, S, S) uint8; ``bone_mask`` (n, S, S) uint8 (0/1);
  ``frame_stamp_ns`` (n,) int64; ``frame_pose`` (n, 4, 4) float64 patient_from_probe (x along the
  array, cranial; y elevation; z the beam); ``frame_label`` (n,) uint8 1 = facet;
  ``frame_joint`` (n,) str, the joint in the window ("" for none); ``frame_offset_m`` (n,) float64
  the sweep's target joint along the array from the central beam (+ cranial); ``info_json``: joint,
  side, its ``joint_m``, the sweep's centre and plane, the count error, speed, force, probe settings.

Patient frame (``simrig.patient``): y cranial, z out of the back, x = y cross z: the patient's
right side for a prone patient.  ``right`` sweeps run at +x, ``left`` at -x.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from operators.levels.dataset import FrameSet, git_revision, resize_frame, write_npz

FloatArray = NDArray[np.float64]

FORMAT = "sonoflow-facets-1"
MANIFEST = "manifest.json"
JOINTS: tuple[str, ...] = ("L5-S1", "L4-L5", "L3-L4", "L2-L3", "L1-L2")
SIDES: tuple[str, ...] = ("left", "right")
SIDE_SIGN = {"left": -1.0, "right": 1.0}
REFERENCE_SEEDS = tuple(range(990_000, 990_032))
"""The population the robot's no-image prior comes from; never a dataset subject (those are S * 1000 + k;
:func:`subject_seeds` refuses a seed whose subjects would be these)."""
SPLIT_FRACTIONS = (12, 3, 4)
"""The seed's train / validation / test subjects (ch. 6.2.8), scaled to the cohort."""


class FacetDatasetError(ValueError):
    """A facet dataset directory, subject file or request that is missing, malformed or impossible."""


@dataclass(frozen=True)
class FacetSettings:
    """What defines a dataset besides its subjects (written into the manifest)."""

    size: int = 64
    frame_hz: float = 13.0
    speed_mps: float = 0.005
    force_n: float = 2.0
    n_lines: int = 128
    n_samples: int = 256
    depth_m: float = 0.070
    half_angle_deg: float = 20.0
    sweep_length_m: float = 0.050
    label_half_window_m: float = 0.005
    slice_tolerance_m: float = 0.008
    count_error_sd_m: float = 0.003
    joints: tuple[str, ...] = JOINTS
    sides: tuple[str, ...] = SIDES

    def __post_init__(self) -> None:
        unknown = [j for j in self.joints if j not in JOINTS] + [s for s in self.sides if s not in SIDES]
        if unknown:
            raise FacetDatasetError(f"unknown joints or sides {unknown}: joints are {JOINTS}, sides {SIDES}")
        if not (self.speed_mps > 0 and self.frame_hz > 0 and self.sweep_length_m > 0 and self.size >= 16):
            raise FacetDatasetError("speed, frame rate and sweep length must be positive and size at least 16")


def quick_settings() -> FacetSettings:
    """Two joints per side, 40 mm sweeps at half the frame rate, 64 scanlines of 128 samples (a quarter
    of the rendering; the stored 64 x 64 frames look alike): about 210 frames, 5 s per subject."""
    return FacetSettings(frame_hz=6.5, sweep_length_m=0.040, joints=("L4-L5", "L3-L4"), n_lines=64, n_samples=128)


def medium_settings() -> FacetSettings:
    """All five joints and 50 mm sweeps as the full profile, rendered and sampled as the quick one
    (64 scanlines, 6.5 Hz): about 660 frames, 20 s per subject; 19 subjects give the seed's 40 test joints."""
    return replace(quick_settings(), sweep_length_m=0.050, joints=JOINTS)


PROFILES: dict[str, Callable[[], FacetSettings]] = {"quick": quick_settings, "medium": medium_settings,
                                                     "full": FacetSettings}


# --------------------------------------------------------------------------- ground truth


@dataclass(frozen=True)
class FacetJoint:
    name: str  # "L4-L5": upper-lower
    side: str  # "left" (-x) or "right" (+x)
    position_m: FloatArray  # (3,) in the patient frame


def joint_centres(patient: Any) -> list[FacetJoint]:
    """Each facet joint's centre: the midpoint of the lower vertebra's superior and the upper one's
    inferior articular process on that side (the cleft between them; ``simrig.anatomy.vertebra``).
    ``Patient.ground_truth()``'s ``facet_joints`` leave out the lordotic tilt, which moves the
    cleft several millimetres along the spine; this is where the bone is."""
    names = patient.solids.names
    centres = np.asarray(patient.solids._centres, dtype=np.float64)  # the primitives' centres, patient frame
    out = []
    for truth in patient.ground_truth()["facet_joints"]:
        upper, lower = str(truth["name"]).split("-")
        for side in SIDES:
            sign = SIDE_SIGN[side]
            parts = []
            for owner, process in ((lower, "superior articular"), (upper, "inferior articular")):
                idx = [i for i, n in enumerate(names) if n == f"{owner} {process}" and np.sign(centres[i, 0]) == sign]
                if len(idx) != 1:
                    raise FacetDatasetError(f"subject {patient.seed}: {len(idx)} {owner} {process} solids on the "
                                            f"{side}, expected 1")
                parts.append(centres[idx[0]])
            out.append(FacetJoint(str(truth["name"]), side, 0.5 * (parts[0] + parts[1])))
    return out


@lru_cache(maxsize=1)
def reference_table() -> dict[str, dict[str, float]]:
    """Per joint, over :data:`REFERENCE_SEEDS`: the mean distance of the joint from the midline
    (``x_m``, both sides) and its mean offset along the spine from the upper vertebra's spinous
    tip (``offset_y_m``; negative: caudal of the tip).  What a robot knows with no image."""
    from simrig.patient import Patient

    xs: dict[str, list[float]] = {j: [] for j in JOINTS}
    offsets: dict[str, list[float]] = {j: [] for j in JOINTS}
    for seed in REFERENCE_SEEDS:
        patient = Patient.from_seed(seed)
        tips = patient.ground_truth()["spinous_y_m"]
        for joint in joint_centres(patient):
            if joint.name in xs:
                xs[joint.name].append(abs(float(joint.position_m[0])))
                offsets[joint.name].append(float(joint.position_m[1]) - float(tips[joint.name.split("-")[0]]))
    return {j: {"x_m": float(np.mean(xs[j])), "offset_y_m": float(np.mean(offsets[j]))} for j in JOINTS}


def frame_labels(poses: FloatArray, joints: Sequence[FacetJoint], settings: FacetSettings) -> tuple[
        NDArray[np.uint8], NDArray[np.str_]]:
    """Facet (1) / no facet (0) per ``(n, 4, 4)`` pose and the joint in its window (see the module
    docstring for the rule); the nearest along the array when two qualify."""
    n = len(poses)
    labels = np.zeros(n, dtype=np.uint8)
    names = np.full(n, "", dtype="<U8")
    best = np.full(n, np.inf)
    for joint in joints:
        rel = joint.position_m[None, :] - poses[:, :3, 3]
        along = np.einsum("ni,ni->n", rel, poses[:, :3, 0])
        across = np.einsum("ni,ni->n", rel, poses[:, :3, 1])
        depth = np.einsum("ni,ni->n", rel, poses[:, :3, 2])
        hit = ((np.abs(along) <= settings.label_half_window_m) & (np.abs(across) <= settings.slice_tolerance_m)
               & (depth > 0) & (depth < settings.depth_m) & (np.abs(along) < best))
        labels[hit] = 1
        names[hit] = joint.name
        best[hit] = np.abs(along[hit])
    return labels, names


def along_offset_m(poses: FloatArray, position_m: FloatArray) -> FloatArray:
    """A point's distance along the array from each pose's central beam (+ towards probe x, cranial)."""
    return np.asarray(np.einsum("ni,ni->n", position_m[None, :] - poses[:, :3, 3], poses[:, :3, 0]), dtype=np.float64)


# --------------------------------------------------------------------------- sweeps


def _seed_words(*words: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(w) % 2**63 for w in words])


def sweep_poses(patient: Any, centre_y_m: float, plane_x_m: float, settings: FacetSettings) -> tuple[
        NDArray[np.int64], FloatArray]:
    """Stamps (ns) and poses of a sweep from ``centre_y_m - L/2`` to ``+ L/2`` at ``speed_mps``."""
    from simrig.ultrasound import probe_pose

    duration_s = settings.sweep_length_m / settings.speed_mps
    n = int(np.floor(duration_s * settings.frame_hz + 1e-9)) + 1
    stamps = np.round(np.arange(n) * 1e9 / settings.frame_hz).astype(np.int64)
    y0 = centre_y_m - 0.5 * settings.sweep_length_m
    poses = np.stack([probe_pose(patient, y0 + settings.speed_mps * t * 1e-9, "paramedian_sagittal",
                                 lateral_offset_m=plane_x_m) for t in stamps])
    return stamps, poses


def _bone_cells(mask: NDArray[np.bool_], size: int) -> NDArray[np.uint8]:
    """The visible-bone mask on the stored grid: a cell is bone when any of its samples is."""
    import cv2

    area = cv2.resize(mask.astype(np.float32), (size, size), interpolation=cv2.INTER_AREA)
    return (area > 0).astype(np.uint8)


def simulate_sweep(patient: Any, joint: str, side: str, session: int, settings: FacetSettings) -> dict[str, Any]:
    """One sweep of ``patient`` over ``joint`` on ``side``: the arrays of its ``.npz`` by key."""
    from simrig.ultrasound import ProbeGeometry, draw_session_settings, render_frame

    table = reference_table()[joint]
    truth = patient.ground_truth()
    rng = np.random.default_rng(_seed_words(patient.seed, session, 0xFAC7))
    sd = settings.count_error_sd_m
    count_error_m = float(np.clip(rng.normal(0.0, sd), -2.5 * sd, 2.5 * sd)) if sd > 0 else 0.0
    upper = joint.split("-")[0]
    centre_y_m = float(truth["spinous_y_m"][upper]) + count_error_m + table["offset_y_m"]
    plane_x_m = SIDE_SIGN[side] * table["x_m"]
    stamps, poses = sweep_poses(patient, centre_y_m, plane_x_m, settings)
    joints = [j for j in joint_centres(patient) if j.side == side]
    target = next(j for j in joints if j.name == joint)
    labels, names = frame_labels(poses, joints, settings)

    session_rng = np.random.default_rng(_seed_words(patient.seed, session, 0x5E55))
    probe = draw_session_settings(ProbeGeometry.trapezoidal(
        half_angle_deg=settings.half_angle_deg, n_lines=settings.n_lines, n_samples=settings.n_samples,
        depth_m=settings.depth_m), session_rng)
    noise_rng = np.random.default_rng(_seed_words(patient.seed, session, 0x4015E))
    frames, masks = [], []
    for pose in poses:
        frame = render_frame(patient, pose, probe, force_n=settings.force_n, noise_rng=noise_rng)
        frames.append(resize_frame(frame.bmode, settings.size))
        masks.append(_bone_cells(frame.bone_mask, settings.size))
    info = {
        "joint": joint, "side": side, "session": session, "joint_m": [float(v) for v in target.position_m],
        "centre_y_m": centre_y_m, "plane_x_m": plane_x_m, "count_error_m": count_error_m,
        "speed_mps": settings.speed_mps, "force_n": settings.force_n, "length_m": settings.sweep_length_m,
        "probe": {k: v for k, v in asdict(probe).items() if isinstance(v, (int, float, str, tuple))},
    }
    return {
        "frames": np.stack(frames).astype(np.uint8),
        "bone_mask": np.stack(masks).astype(np.uint8),
        "frame_stamp_ns": stamps,
        "frame_pose": poses.astype(np.float64),
        "frame_label": labels,
        "frame_joint": names,
        "frame_offset_m": along_offset_m(poses, target.position_m),
        "info_json": np.asarray(json.dumps(info, sort_keys=True)),
    }


def sweep_name(joint: str, side: str) -> str:
    return f"{joint}_{side}"


def generate_subject(seed: int, settings: FacetSettings) -> dict[str, Any]:
    """Every sweep of one subject (joints x sides, left first) as the arrays of its ``.npz``."""
    from simrig.patient import Patient

    patient = Patient.from_seed(seed)
    arrays: dict[str, Any] = {}
    names = []
    session = 0
    for joint in settings.joints:
        for side in settings.sides:
            name = sweep_name(joint, side)
            names.append(name)
            for key, value in simulate_sweep(patient, joint, side, session, settings).items():
                arrays[f"{name}/{key}"] = value
            session += 1
    truth = patient.ground_truth()
    truth["facet_centres"] = [{"name": j.name, "side": j.side, "position_m": [float(v) for v in j.position_m]}
                              for j in joint_centres(patient)]
    arrays["sweeps"] = np.asarray(names)
    arrays["ground_truth_json"] = np.asarray(json.dumps(truth, sort_keys=True, default=float))
    return arrays


# --------------------------------------------------------------------------- cohort


def split_counts(n_subjects: int) -> tuple[int, int, int]:
    """(train, validation, test) subjects: the seed's 12/3/4 scaled, at least one of each."""
    if n_subjects < 3:
        raise FacetDatasetError(f"--subjects {n_subjects}: need at least 3 (train, validation and test)")
    total = sum(SPLIT_FRACTIONS)
    n_val = max(1, round(n_subjects * SPLIT_FRACTIONS[1] / total))
    n_test = max(1, round(n_subjects * SPLIT_FRACTIONS[2] / total))
    return n_subjects - n_val - n_test, n_val, n_test


def subject_seeds(n_subjects: int, seed: int) -> list[tuple[int, str]]:
    """``(subject seed, split)``: subjects ``seed * 1000 + k``, the first train, then validation, then test."""
    if not 0 <= seed < 9_000_000 or n_subjects > 1000:
        raise FacetDatasetError(f"--seed {seed} / --subjects {n_subjects}: seed 0..8999999, at most 1000 subjects")
    n_train, n_val, _ = split_counts(n_subjects)
    clash = sorted(set(range(seed * 1000, seed * 1000 + n_subjects)) & set(REFERENCE_SEEDS))
    if clash:
        raise FacetDatasetError(f"--seed {seed}: subjects {clash[0]}.. are the no-image prior's reference "
                                f"population ({REFERENCE_SEEDS[0]}..{REFERENCE_SEEDS[-1]}); use another seed")
    return [(seed * 1000 + k, "train" if k < n_train else ("val" if k < n_train + n_val else "test"))
            for k in range(n_subjects)]


def _subject_task(args: tuple[int, str, FacetSettings, str]) -> dict[str, Any]:
    seed, split, settings, out_dir = args
    start = time.perf_counter()
    arrays = generate_subject(seed, settings)
    name = f"subject-{seed:07d}.npz"
    digest = write_npz(Path(out_dir) / name, arrays)
    truth = json.loads(str(arrays["ground_truth_json"]))
    labels = np.concatenate([arrays[f"{n}/frame_label"] for n in arrays["sweeps"]])
    entry = {"seed": seed, "split": split, "file": name, "sha256": digest, "height_m": truth["params"]["height_m"],
             "bmi": truth["params"]["bmi"], "female": truth["female"], "sweeps": [str(n) for n in arrays["sweeps"]],
             "frames": int(labels.size), "facet_frames": int(labels.sum())}
    return {"entry": entry, "wall_s": time.perf_counter() - start}


def generate_dataset(out_dir: Path | str, n_subjects: int, seed: int, settings: FacetSettings, *, jobs: int = 1,
                     progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Write every subject's ``.npz`` and ``manifest.json``; return the manifest and wall times.
    Subjects run in ``jobs`` spawned processes; the files do not depend on ``jobs``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    revision = git_revision()
    tasks = [(s, split, settings, str(out)) for s, split in subject_seeds(n_subjects, seed)]
    reference_table()
    say = progress or (lambda _: None)
    results: list[dict[str, Any]] = []
    if jobs > 1 and len(tasks) > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(min(jobs, len(tasks))) as pool:
            for result in pool.imap(_subject_task, tasks, chunksize=1):
                results.append(result)
                say(_progress(len(results), len(tasks), result))
    else:
        for task in tasks:
            results.append(_subject_task(task))
            say(_progress(len(results), len(tasks), results[-1]))
    settings_dict = asdict(settings)
    manifest = {
        "format": FORMAT, "generator": "operators.facets.dataset.generate_dataset", "git_revision": revision,
        "seed": seed, "settings": settings_dict, "reference_table": reference_table(),
        "subjects": [r["entry"] for r in results],
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return {"manifest": manifest, "wall_s": [r["wall_s"] for r in results]}


def _progress(k: int, n: int, result: dict[str, Any]) -> str:
    e = result["entry"]
    return (f"[{k}/{n}] subject {e['seed']} ({e['split']}, BMI {e['bmi']:.1f}): {len(e['sweeps'])} sweeps, "
            f"{e['frames']} frames ({e['facet_frames']} facet) in {result['wall_s']:.0f} s")


# --------------------------------------------------------------------------- reading


@dataclass(frozen=True, eq=False)
class FacetSweep:
    name: str
    info: dict[str, Any]
    frames: NDArray[np.uint8]
    bone_mask: NDArray[np.uint8]
    frame_stamp_ns: NDArray[np.int64]
    frame_pose: FloatArray
    frame_label: NDArray[np.uint8]
    frame_joint: NDArray[np.str_]
    frame_offset_m: FloatArray


_SWEEP_KEYS = ("frames", "bone_mask", "frame_stamp_ns", "frame_pose", "frame_label", "frame_joint", "frame_offset_m")


@dataclass(frozen=True, eq=False)
class FacetSubject:
    seed: int
    ground_truth: dict[str, Any]
    sweeps: dict[str, FacetSweep]


def load_subject(path: Path | str) -> FacetSubject:
    """Read a ``subject-SEED.npz``; a clear error naming the file and key when it is malformed."""
    import zipfile

    path = Path(path)
    if not path.is_file():
        raise FacetDatasetError(f"{path}: no such subject file")
    try:
        with np.load(path, allow_pickle=False) as data:
            truth = json.loads(str(data["ground_truth_json"]))
            sweeps = {}
            for name in (str(n) for n in data["sweeps"]):
                fields = {key: data[f"{name}/{key}"] for key in _SWEEP_KEYS}
                sweeps[name] = FacetSweep(name=name, info=json.loads(str(data[f"{name}/info_json"])), **fields)
    except KeyError as exc:
        raise FacetDatasetError(f"{path}: missing array {exc} (not a {FORMAT} subject file)") from exc
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise FacetDatasetError(f"{path}: cannot read: {exc}") from exc
    return FacetSubject(seed=int(truth["seed"]), ground_truth=truth, sweeps=sweeps)


def load_manifest(root: Path | str) -> dict[str, Any]:
    """The dataset's ``manifest.json``; a clear error when the directory is not a facet dataset."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise FacetDatasetError(f"{root}: no {MANIFEST} (make one with `sonoflow dataset facets --out {root}`)")
    try:
        manifest: dict[str, Any] = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise FacetDatasetError(f"{path}: not JSON: {exc}") from exc
    if manifest.get("format") != FORMAT:
        raise FacetDatasetError(f"{path}: format {manifest.get('format')!r}, expected {FORMAT!r}")
    return manifest


def manifest_sha256(root: Path | str) -> str:
    return hashlib.sha256((Path(root) / MANIFEST).read_bytes()).hexdigest()


def split_entries(root: Path | str, split: str) -> list[dict[str, Any]]:
    """The manifest's subjects of ``split`` (``all``: every subject, for a cohort held out whole)."""
    entries = [e for e in load_manifest(root)["subjects"] if split in ("all", e["split"])]
    if not entries:
        raise FacetDatasetError(f"{root}: no {split!r} subjects in the manifest")
    return entries


def load_frames(root: Path | str, split: str) -> FrameSet:
    """Frames and facet labels of one split, flattened (``operators.levels.dataset.FrameSet``)."""
    parts = []
    for entry in split_entries(root, split):
        subject = load_subject(Path(root) / entry["file"])
        for name, sweep in subject.sweeps.items():
            parts.append((sweep.frames, sweep.frame_label.astype(np.int64), subject.seed, name))
    return FrameSet(
        frames=np.concatenate([p[0] for p in parts]),
        labels=np.concatenate([p[1] for p in parts]),
        subjects=np.concatenate([np.full(len(p[1]), p[2], dtype=np.int64) for p in parts]),
        sweeps=np.concatenate([np.full(len(p[1]), p[3]) for p in parts]),
    )


def with_joints(settings: FacetSettings, joints: Sequence[str], sides: Sequence[str] | None = None) -> FacetSettings:
    """``settings`` for other joints (and sides), validated."""
    return replace(settings, joints=tuple(joints), sides=tuple(sides) if sides is not None else settings.sides)
