"""Simulated spine cohorts like the seed's Datasets I and II (ch. 6.2.4, Table 6.1), made with the rig.

Dataset I: transverse sweeps from the sacrum past L1 at 2 N and 20 mm/s, every frame labelled
vertebra (spinous process under the probe) or gap.  Dataset II: the same sweep at 2, 10 and 15 N x
12, 20 and 40 mm/s, force and frames synchronised.  ``protocol`` is the sweep the seed tested on
(10 N below BMI 23, else 15 N, at 20 mm/s, section 6.2.5); it is one cell of Dataset II.

Each sweep runs in-process as the flow runs it (``flows/rig_sweep.yaml``): ``RobotSim`` with
``RigConfig.realistic`` (ATI Gamma sensor, realistic tissue, breath-hold), a subject-fitted sweep
from ``simrig.sweep`` (start within 15 mm of S1, end past L1), the wrench sampled at the flow's
100 Hz, frames rendered by ``simrig.ultrasound.render_frame`` at the seed's 13 Hz from the pose and
the measured normal force, with the session's scanner settings, gel drying and receiver noise as
``UsEmulator`` draws them (session = sweep index).  Every random draw comes from the subject seed
and the sweep index, so the same command writes the same bytes.

Frames are stored resized to the classifier's input (default 128 x 128, ``cv2.INTER_AREA``): the
emulator's 512 x 256 frame (70 mm deep, 38 mm wide) becomes 0.55 mm per row and 0.30 mm per
column, which keeps the spinous tip echo and its shadow (a 3 mm x 7 mm box: 10 x 13 pixels) while a
ResNet18 on it costs a third of the seed's 224 x 224 (about 0.6 GFLOP per frame, within the 15 ms
budget on 2 cores), and a subject's sweeps stay a few MB.  The operator resizes live frames with
the same :func:`resize_frame`.

File format (``subject-SEED.npz``, written with fixed zip timestamps so the bytes are
reproducible; read with :func:`load_subject`):

- ``sweeps``: names of the sweeps in the file (str array), e.g. ``I_2N_20mms``, ``II_10N_12mms``;
- ``ground_truth_json``: ``Patient.ground_truth()`` as JSON (str scalar);
- per sweep ``NAME/KEY``: ``frames`` (n, H, W) uint8; ``frame_stamp_ns`` (n,) int64 sim time;
  ``frame_position_m`` (n, 3) probe position in the patient (anatomy) frame, y along the spine;
  ``frame_label`` (n,) uint8, 1 = spinous process (or sacral crest) under the probe centre;
  ``frame_level`` (n,) str, the level nearest the probe; ``frame_force_n`` (n,) the normal force
  the frame was rendered at; ``frame_coupled`` (n,) float32 fraction of scanlines in contact;
  ``frame_indentation_m`` (n, lines) float32 skin indentation per scanline (line 0 at probe -x);
  ``wrench_stamp_ns`` (m,) int64 at 100 Hz; ``wrench_force_n`` (m, 3) Fx, Fy, Fz in the probe
  frame; ``wrench_position_m`` (m, 3) probe position; ``info_json`` (str scalar): force, speed,
  start and length, move start and end (ns), session settings.

``manifest.json`` lists the subjects (seed, split, height, BMI, sex, sweeps, frames, file, sha256),
the generator settings and the git revision.
"""

from __future__ import annotations

import hashlib
import io
import json
import subprocess
import time
import zipfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
UInt8Array = NDArray[np.uint8]

FRAME_HZ = 13.0
"""The seed's frame rate (L8-3 at 13 Hz, Datasets I-II)."""
WRENCH_HZ = 100
"""The flow's wrench rate (robot ticks at 100 Hz)."""
DEFAULT_SIZE = 128
MANIFEST = "manifest.json"
FORMAT_VERSION = 1
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


class DatasetError(ValueError):
    """A cohort directory or subject file that is missing, malformed or of another format."""


# --------------------------------------------------------------------------- sweeps


@dataclass(frozen=True)
class SweepSpec:
    """One acquisition: ``force_n`` None means the seed's protocol force from the BMI."""

    dataset: str  # "I", "II" or "protocol"
    speed_mps: float
    force_n: float | None

    def name(self, bmi: float) -> str:
        force = self.resolved_force_n(bmi)
        return f"{self.dataset}_{force:g}N_{self.speed_mps * 1000:g}mms"

    def resolved_force_n(self, bmi: float) -> float:
        from simrig.sweep import default_force_n

        return default_force_n(bmi) if self.force_n is None else self.force_n


DATASET_I = (SweepSpec("I", 0.020, 2.0),)
DATASET_II = tuple(SweepSpec("II", v, f) for f in (2.0, 10.0, 15.0) for v in (0.012, 0.020, 0.040))
PROTOCOL = (SweepSpec("protocol", 0.020, None),)
PRESETS: dict[str, tuple[SweepSpec, ...]] = {"I": DATASET_I, "II": DATASET_II, "protocol": PROTOCOL}


def parse_sweeps(text: str) -> tuple[SweepSpec, ...]:
    """``"I,protocol"`` -> the sweeps of those presets (I: 2 N at 20 mm/s; II: the 3 x 3 grid;
    protocol: BMI force at 20 mm/s), in order, without repeats."""
    out: list[SweepSpec] = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        if part not in PRESETS:
            raise DatasetError(f"unknown sweep set {part!r} in {text!r}: use a comma list of {', '.join(PRESETS)}")
        out.extend(s for s in PRESETS[part] if s not in out)
    if not out:
        raise DatasetError(f"no sweeps in {text!r}")
    return tuple(out)


def unique_sweeps(specs: Sequence[SweepSpec], bmi: float) -> list[SweepSpec]:
    """Drop a protocol sweep that Dataset II already holds (same force and speed)."""
    seen: set[tuple[float, float]] = set()
    out = []
    for s in specs:
        key = (s.resolved_force_n(bmi), s.speed_mps)
        if key not in seen:
            seen.add(key)
            out.append(s)
    return out


@dataclass(frozen=True)
class GeneratorSettings:
    """What defines a cohort besides the subject seeds (written into the manifest)."""

    size: int = DEFAULT_SIZE
    frame_hz: float = FRAME_HZ
    wrench_hz: int = WRENCH_HZ
    sensor: str = "ati_gamma"
    n_lines: int = 256
    n_samples: int = 512
    depth_m: float = 0.070
    gel_drying_per_min: float = 0.05
    max_length_m: float | None = None
    """Cut every sweep to this length (the quick profile); None: from S1 past L1."""


# --------------------------------------------------------------------------- frames


def resize_frame(bmode: NDArray[Any], size: int) -> UInt8Array:
    """A B-mode frame (rows = depth) as the classifier's ``size`` x ``size`` uint8 input."""
    import cv2

    if bmode.ndim != 2:
        raise DatasetError(f"a B-mode frame is 2-D (rows, cols), got shape {bmode.shape}")
    pixels = np.ascontiguousarray(bmode, dtype=np.uint8)
    if pixels.shape == (size, size):
        return pixels
    return np.asarray(cv2.resize(pixels, (size, size), interpolation=cv2.INTER_AREA), dtype=np.uint8)


def _seed_int(*words: int) -> int:
    """A 63-bit seed from integer words (numpy SeedSequence), for APIs that take an int."""
    return int(np.random.SeedSequence([w % 2**63 for w in words]).generate_state(2, np.uint64)[0] >> np.uint64(1))


def simulate_sweep(patient: Any, surface: Any, spec: SweepSpec, session: int,
                   settings: GeneratorSettings) -> dict[str, Any]:
    """One sweep of ``patient``: wrench at ``wrench_hz``, frames at ``frame_hz`` (arrays by key)."""
    from simrig.robot import RigConfig, RobotSim
    from simrig.sweep import SweepConfig, sweep_command, sweep_duration_ns
    from simrig.ultrasound import ProbeGeometry, draw_session_settings, render_frame

    force_n = spec.resolved_force_n(patient.params.bmi)
    cfg = replace(SweepConfig.for_patient(patient, spec.speed_mps), force_n=force_n)
    if settings.max_length_m is not None:
        cfg = replace(cfg, length_m=min(cfg.length_m, settings.max_length_m))
    # As UsEmulator.setup draws them: session settings from (subject seed, session).
    session_rng = np.random.default_rng(np.random.SeedSequence([patient.seed % 2**63, session, 0x5E55]))
    probe0 = draw_session_settings(
        ProbeGeometry.linear(n_lines=settings.n_lines, n_samples=settings.n_samples, depth_m=settings.depth_m),
        session_rng)
    noise_rng = np.random.default_rng(np.random.SeedSequence([patient.seed % 2**63, session, 0x4015E]))
    # The probe is placed at the sweep's start, as a sonographer places it: started on S1 (the rig's
    # default) it ramped the force while moving to the start, and every sweep's signals began on S1,
    # which let a model read the level off the position alone (docs/levels.md, position prior).
    rig = RigConfig.realistic(settings.sensor, noise_seed=_seed_int(patient.seed, session, 0x5160),
                              start_patient_xy_m=cfg.start_patient_xy_m)

    wrench_t, wrench_f, wrench_p = [], [], []
    frames, frame_t, frame_p, frame_label, frame_level, frame_force, frame_coupled = [], [], [], [], [], [], []
    frame_indent: list[NDArray[np.float32]] = []
    with RobotSim(rig, surface) as sim:
        steps = sweep_duration_ns(cfg) // sim.step_ns
        wrench_every = round(1e9 / settings.wrench_hz) // sim.step_ns
        frame_period_ns = round(1e9 / settings.frame_hz)
        next_frame_ns = 0
        for _ in range(steps):
            sim.submit_command(sweep_command(sim.sim_time_ns, 0, cfg, surface))
            sim.step(1)
            now_ns = sim.sim_time_ns
            if sim.step_count % wrench_every == 0:
                pose = sim.anatomy_from_probe()
                wrench_t.append(now_ns)
                wrench_f.append(np.asarray(sim.probe_wrench().force_n, dtype=np.float64))
                wrench_p.append(np.asarray(pose.position_m, dtype=np.float64))
            if now_ns >= next_frame_ns:
                next_frame_ns += frame_period_ns
                pose = sim.anatomy_from_probe()
                fz = max(0.0, float(sim.probe_wrench().force_n[2]))  # the emulator's input: the measured Fz
                dryness = min(1.0, probe0.gel_dryness + settings.gel_drying_per_min * now_ns / 60e9)
                probe = replace(probe0, gel_dryness=round(dryness, 2))
                frame = render_frame(patient, pose.matrix, probe, force_n=fz, noise_rng=noise_rng)
                frames.append(resize_frame(frame.bmode, settings.size))
                frame_t.append(now_ns)
                frame_p.append(np.asarray(pose.position_m, dtype=np.float64))
                frame_label.append(int(frame.vertebra_present))
                frame_level.append(frame.level or "")
                frame_force.append(fz)
                frame_coupled.append(float(np.mean(frame.coupled)))
                indent = np.asarray(frame.indentation_m, dtype=np.float32).reshape(-1)
                frame_indent.append(indent if indent.size == settings.n_lines else
                                    np.full(settings.n_lines, float(indent.mean()) if indent.size else 0.0, np.float32))
    move_start_ns = round((cfg.force_ramp_s + cfg.settle_s) * 1e9)
    info = {
        "dataset": spec.dataset, "force_n": force_n, "speed_mps": spec.speed_mps, "session": session,
        "start_y_m": cfg.start_patient_xy_m[1], "length_m": cfg.length_m,
        "move_start_ns": move_start_ns, "move_end_ns": int(sweep_duration_ns(cfg)),
        "probe": {k: v for k, v in asdict(probe0).items() if isinstance(v, (int, float, str, tuple))},
    }
    return {
        "frames": np.stack(frames).astype(np.uint8),
        "frame_stamp_ns": np.asarray(frame_t, dtype=np.int64),
        "frame_position_m": np.asarray(frame_p, dtype=np.float64),
        "frame_label": np.asarray(frame_label, dtype=np.uint8),
        "frame_level": np.asarray(frame_level, dtype="<U4"),
        "frame_force_n": np.asarray(frame_force, dtype=np.float64),
        "frame_coupled": np.asarray(frame_coupled, dtype=np.float32),
        "frame_indentation_m": np.stack(frame_indent).astype(np.float32),
        "wrench_stamp_ns": np.asarray(wrench_t, dtype=np.int64),
        "wrench_force_n": np.asarray(wrench_f, dtype=np.float64),
        "wrench_position_m": np.asarray(wrench_p, dtype=np.float64),
        "info_json": np.asarray(json.dumps(info, sort_keys=True)),
    }


def subject_surface(patient: Any, settings: GeneratorSettings) -> Any:
    """The contact grid the flow's robot uses (``GriddedTissue.from_surface`` defaults), cut in y
    to the sweep plus 4 cm (the grid beyond is never touched; half the build time for a full sweep)."""
    from simrig.sweep import SweepConfig
    from simrig.tissue_contact import GriddedTissue

    cfg = SweepConfig.for_patient(patient, 0.020)
    length = cfg.length_m if settings.max_length_m is None else min(cfg.length_m, settings.max_length_m)
    end = min(0.30, cfg.start_patient_xy_m[1] + length + 0.04)
    return GriddedTissue.from_surface(patient, y_range_m=(-0.04, end))


def generate_subject(seed: int, specs: Sequence[SweepSpec], settings: GeneratorSettings) -> dict[str, Any]:
    """Every sweep of one subject as the arrays of its ``.npz`` (keys ``NAME/KEY``)."""
    from simrig.patient import Patient

    patient = Patient.from_seed(seed)
    surface = subject_surface(patient, settings)
    arrays: dict[str, Any] = {}
    names = []
    for session, spec in enumerate(unique_sweeps(specs, patient.params.bmi)):
        name = spec.name(patient.params.bmi)
        names.append(name)
        for key, value in simulate_sweep(patient, surface, spec, session, settings).items():
            arrays[f"{name}/{key}"] = value
    arrays["sweeps"] = np.asarray(names)
    arrays["ground_truth_json"] = np.asarray(json.dumps(patient.ground_truth(), sort_keys=True))
    return arrays


# --------------------------------------------------------------------------- files


def write_npz(path: Path, arrays: dict[str, Any]) -> str:
    """``np.savez_compressed`` with fixed member timestamps (numpy stamps them with the wall clock),
    so the same arrays give the same bytes; returns the file's sha256."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for key in sorted(arrays):
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            archive.writestr(info, member.getvalue(), compresslevel=6)
    data = buffer.getvalue()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".part")
    tmp.write_bytes(data)
    tmp.replace(path)
    return hashlib.sha256(data).hexdigest()


@dataclass(frozen=True, eq=False)
class SweepData:
    """One sweep of a subject file (see the module docstring for the fields)."""

    name: str
    info: dict[str, Any]
    frames: UInt8Array
    frame_stamp_ns: NDArray[np.int64]
    frame_position_m: FloatArray
    frame_label: UInt8Array
    frame_level: NDArray[np.str_]
    frame_force_n: FloatArray
    frame_coupled: NDArray[np.float32]
    frame_indentation_m: NDArray[np.float32]
    wrench_stamp_ns: NDArray[np.int64]
    wrench_force_n: FloatArray
    wrench_position_m: FloatArray


@dataclass(frozen=True, eq=False)
class SubjectData:
    seed: int
    ground_truth: dict[str, Any]
    sweeps: dict[str, SweepData] = field(default_factory=dict)


_SWEEP_KEYS = ("frames", "frame_stamp_ns", "frame_position_m", "frame_label", "frame_level", "frame_force_n",
               "frame_coupled", "frame_indentation_m", "wrench_stamp_ns", "wrench_force_n", "wrench_position_m")


def load_subject(path: Path | str) -> SubjectData:
    """Read a ``subject-SEED.npz``; a clear error naming the file and key when it is malformed."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such subject file")
    try:
        with np.load(path, allow_pickle=False) as data:
            names = [str(n) for n in data["sweeps"]]
            truth = json.loads(str(data["ground_truth_json"]))
            sweeps = {}
            for name in names:
                fields = {key: data[f"{name}/{key}"] for key in _SWEEP_KEYS}
                info = json.loads(str(data[f"{name}/info_json"]))
                sweeps[name] = SweepData(name=name, info=info, **fields)
    except KeyError as exc:
        raise DatasetError(f"{path}: missing array {exc} (not a spine dataset file of format {FORMAT_VERSION})") \
            from exc
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise DatasetError(f"{path}: cannot read: {exc}") from exc
    return SubjectData(seed=int(truth["seed"]), ground_truth=truth, sweeps=sweeps)


def load_manifest(root: Path | str) -> dict[str, Any]:
    """The cohort's ``manifest.json``; a clear error when the directory is not a cohort."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{root}: no {MANIFEST} (generate one with `sonoflow dataset spine --out {root}`)")
    try:
        manifest: dict[str, Any] = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not JSON: {exc}") from exc
    if manifest.get("format") != f"sonoflow-spine-{FORMAT_VERSION}":
        raise DatasetError(f"{path}: format {manifest.get('format')!r}, expected sonoflow-spine-{FORMAT_VERSION}")
    return manifest


def manifest_sha256(root: Path | str) -> str:
    return hashlib.sha256((Path(root) / MANIFEST).read_bytes()).hexdigest()


@dataclass(frozen=True, eq=False)
class FrameSet:
    """Frames of a cohort split, flattened: what the classifier trains and is scored on."""

    frames: UInt8Array  # (n, H, W)
    labels: NDArray[np.int64]  # (n,) 0 gap, 1 vertebra
    subjects: NDArray[np.int64]  # (n,) subject seed of each frame
    sweeps: NDArray[np.str_]  # (n,) sweep name of each frame


def load_frames(root: Path | str, split: str | None = None, *, sweep_prefixes: Iterable[str] | None = None,
                seeds: Iterable[int] | None = None) -> FrameSet:
    """Frames and labels of the subjects of ``split`` ("train", "test"; None: all) or of ``seeds``,
    from the sweeps whose names start with one of ``sweep_prefixes`` (e.g. ``("I_",)``; None: all)."""
    manifest = load_manifest(root)
    wanted = None if seeds is None else {int(s) for s in seeds}
    prefixes = None if sweep_prefixes is None else tuple(sweep_prefixes)
    parts: list[tuple[UInt8Array, NDArray[np.int64], int, str]] = []
    for entry in manifest["subjects"]:
        if (split is not None and entry["split"] != split) or (wanted is not None and entry["seed"] not in wanted):
            continue
        subject = load_subject(Path(root) / entry["file"])
        for name, sweep in subject.sweeps.items():
            if prefixes is None or name.startswith(prefixes):
                parts.append((sweep.frames, sweep.frame_label.astype(np.int64), subject.seed, name))
    if not parts:
        raise DatasetError(f"{root}: no frames for split={split!r} seeds={seeds} sweeps={prefixes}")
    return FrameSet(
        frames=np.concatenate([p[0] for p in parts]),
        labels=np.concatenate([p[1] for p in parts]),
        subjects=np.concatenate([np.full(len(p[1]), p[2], dtype=np.int64) for p in parts]),
        sweeps=np.concatenate([np.full(len(p[1]), p[3]) for p in parts]),
    )


# --------------------------------------------------------------------------- cohort


@dataclass(frozen=True)
class CohortPlan:
    """Which subjects with which sweeps: the part of a cohort the command line chooses."""

    train_seeds: tuple[int, ...]
    test_seeds: tuple[int, ...]
    train_sweeps: tuple[SweepSpec, ...]
    test_sweeps: tuple[SweepSpec, ...]
    settings: GeneratorSettings = GeneratorSettings()

    def __post_init__(self) -> None:
        both = set(self.train_seeds) & set(self.test_seeds)
        if both:
            raise DatasetError(f"subjects in both splits: {sorted(both)}")

    def tasks(self) -> list[tuple[int, str, tuple[SweepSpec, ...], GeneratorSettings]]:
        return ([(s, "train", self.train_sweeps, self.settings) for s in self.train_seeds]
                + [(s, "test", self.test_sweeps, self.settings) for s in self.test_seeds])


def quick_plan(size: int = DEFAULT_SIZE) -> CohortPlan:
    """4 training + 2 test subjects, Dataset I sweeps cut at 80 mm (S1 to about L4): for tests and CI."""
    return CohortPlan(tuple(range(1000, 1004)), tuple(range(2000, 2002)), DATASET_I, DATASET_I,
                      GeneratorSettings(size=size, max_length_m=0.080))


def full_plan(n_train: int = 30, n_test: int = 20, *, train_sweeps: str = "I,II", test_sweeps: str = "I,protocol",
              size: int = DEFAULT_SIZE) -> CohortPlan:
    """``n_train`` training subjects (seeds 1000..) and ``n_test`` test subjects (seeds 2000..)."""
    return CohortPlan(tuple(range(1000, 1000 + n_train)), tuple(range(2000, 2000 + n_test)),
                      parse_sweeps(train_sweeps), parse_sweeps(test_sweeps), GeneratorSettings(size=size))


def _subject_task(task: tuple[int, str, tuple[SweepSpec, ...], GeneratorSettings], out_dir: str,
                  resume: bool = False) -> dict[str, Any]:
    """Worker: generate and write one subject; its manifest entry (and wall time, not stored).
    ``resume``: a file already there that reads back is kept (its arrays are the entry's source)."""
    seed, split, specs, settings = task
    start = time.perf_counter()
    name = f"subject-{seed:05d}.npz"
    path = Path(out_dir) / name
    arrays = _readable(path) if resume else None
    if arrays is not None:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
    else:
        arrays = generate_subject(seed, specs, settings)
        digest = write_npz(path, arrays)
    truth = json.loads(str(arrays["ground_truth_json"]))
    sweeps = [str(n) for n in arrays["sweeps"]]
    labels = np.concatenate([arrays[f"{n}/frame_label"] for n in sweeps])
    entry = {
        "seed": seed, "split": split, "file": name, "sha256": digest,
        "height_m": truth["params"]["height_m"], "bmi": truth["params"]["bmi"], "female": truth["female"],
        "sweeps": sweeps, "frames": int(labels.size), "vertebra_frames": int(labels.sum()),
    }
    return {"entry": entry, "wall_s": time.perf_counter() - start}


def _readable(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile):
        return None


def _run_subject(args: tuple[tuple[int, str, tuple[SweepSpec, ...], GeneratorSettings], str, bool]) -> dict[str, Any]:
    return _subject_task(*args)


def git_revision(repo: Path | None = None) -> str:
    """``git describe --always --dirty`` of the repository (``unknown`` outside one).  Callers read it
    when a run starts: read at the end, a tree edited during a long run marked its output dirty."""
    root = repo or Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty", "--abbrev=40"],
                             capture_output=True, text=True, timeout=20, check=True)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


def generate_cohort(out_dir: Path | str, plan: CohortPlan, *, jobs: int = 1, resume: bool = False,
                    progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Write every subject's ``.npz`` and the ``manifest.json``; return the manifest.

    Subjects run in ``jobs`` spawned processes (forking after PyBullet or torch start is unsafe);
    results are ordered by the plan, so the files and the manifest do not depend on ``jobs``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    revision = git_revision()
    tasks = [(t, str(out), resume) for t in plan.tasks()]
    results: list[dict[str, Any]] = []
    say = progress or (lambda _: None)
    start = time.perf_counter()
    if jobs > 1 and len(tasks) > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(min(jobs, len(tasks))) as pool:
            for k, result in enumerate(pool.imap(_run_subject, tasks, chunksize=1)):
                results.append(result)
                say(_progress_line(k, len(tasks), result, time.perf_counter() - start))
    else:
        for k, task in enumerate(tasks):
            results.append(_run_subject(task))
            say(_progress_line(k, len(tasks), results[-1], time.perf_counter() - start))
    manifest = {
        "format": f"sonoflow-spine-{FORMAT_VERSION}",
        "generator": "operators.levels.dataset.generate_cohort",
        "git_revision": revision,
        "settings": asdict(plan.settings),
        "train_sweeps": [asdict(s) for s in plan.train_sweeps],
        "test_sweeps": [asdict(s) for s in plan.test_sweeps],
        "rig": f"RigConfig.realistic({plan.settings.sensor!r}), probe placed at the sweep's start, breath-hold; "
               "UsEmulator session draws",
        "subjects": [r["entry"] for r in results],
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return {"manifest": manifest, "wall_s": [r["wall_s"] for r in results]}


def _progress_line(k: int, n: int, result: dict[str, Any], elapsed_s: float) -> str:
    e = result["entry"]
    return (f"[{k + 1}/{n}] subject {e['seed']} ({e['split']}, {e['height_m'] * 100:.0f} cm, BMI {e['bmi']:.1f}): "
            f"{len(e['sweeps'])} sweeps, {e['frames']} frames ({e['vertebra_frames']} vertebra) in "
            f"{result['wall_s']:.0f} s; {elapsed_s:.0f} s elapsed")
