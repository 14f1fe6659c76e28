"""A tiny spine cohort in ``sonoflow dataset spine``'s file format, made in seconds for tests.

Signals from ``operators.levels.synthetic`` (force bump at each spinous tip, drift, noise); frames
32 x 32 with a bright tip echo and a black acoustic shadow under it when a process is under the
probe, speckle otherwise, so a tiny classifier can learn them. Not a model of a back: the rig's
cohorts are for the measured numbers; this one makes the commands run end to end in a test.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from operators.levels.dataset import MANIFEST, write_npz
from operators.levels.labels import VERTEBRAE
from operators.levels.synthetic import jittered_tips, synthetic_sweep, synthetic_truth

SIZE = 32
DEPTH_M = 0.070
APERTURE_M = 0.038
SWEEP = "protocol_10N_20mms"


def frame_of(vertebra: bool, rng: np.random.Generator) -> np.ndarray:
    frame = rng.integers(40, 120, size=(SIZE, SIZE)).astype(np.uint8)
    if vertebra:
        frame[8:10, 10:22] = 230
        frame[10:26, 11:21] = 0
    return frame


def subject_arrays(seed: int, height_m: float, bmi: float) -> dict[str, Any]:
    truth = synthetic_truth(jittered_tips(seed))
    truth.update({"seed": seed, "female": bool(seed % 2), "params": {"height_m": height_m, "bmi": bmi}})
    sweep = synthetic_sweep(truth, seed=seed, frame_hz=13.0, start_m=-0.01)
    rng = np.random.default_rng(seed)
    tips = np.array([truth["spinous_y_m"][lv] for lv in truth["levels"]])
    halves = np.array([truth["spinous_half_length_m"][lv] for lv in truth["levels"]])
    y = sweep.frame_positions_m[:, 1]
    under = np.any(np.abs(y[:, None] - tips[None, :]) <= halves[None, :], axis=1) | (y <= halves[0])
    nearest = np.argmin(np.abs(y[:, None] - tips[None, :len(VERTEBRAE)]), axis=1)
    n, m = len(y), len(sweep.force_n)
    coupled = np.ones(n, np.float32)
    coupled[n // 3: n // 3 + 3] = 0.5  # a few poorly coupled frames
    info = {"dataset": "protocol", "force_n": 10.0, "speed_mps": 0.02, "session": 0, "move_start_ns": 1_000_000_000,
            "probe": {"aperture_m": APERTURE_M}}
    arrays: dict[str, Any] = {
        "frames": np.stack([frame_of(bool(u), rng) for u in under]),
        "frame_stamp_ns": sweep.frame_stamps_ns,
        "frame_position_m": sweep.frame_positions_m,
        "frame_label": under.astype(np.uint8),
        "frame_level": np.asarray([VERTEBRAE[k] for k in nearest], dtype="<U4"),
        "frame_force_n": np.full(n, 10.0),
        "frame_coupled": coupled,
        "frame_indentation_m": np.zeros((n, 4), np.float32),
        "wrench_stamp_ns": sweep.pose_stamps_ns,
        "wrench_force_n": np.column_stack([np.zeros(m), sweep.force_n, np.full(m, 10.0)]),
        "wrench_position_m": sweep.positions_m,
        "info_json": np.asarray(json.dumps(info, sort_keys=True)),
    }
    out = {f"{SWEEP}/{k}": v for k, v in arrays.items()}
    out["sweeps"] = np.asarray([SWEEP])
    out["ground_truth_json"] = np.asarray(json.dumps(truth, sort_keys=True))
    return out


def write_cohort(root: Path, train: int = 5, test: int = 3) -> Path:
    """``train`` + ``test`` subjects with heights in every seed group; returns ``root``."""
    root.mkdir(parents=True, exist_ok=True)
    heights = (1.55, 1.72, 1.90)
    entries = []
    for k in range(train + test):
        split = "train" if k < train else "test"
        seed = (1000 + k) if split == "train" else (2000 + k - train)
        height, bmi = heights[k % 3], 20.0 + 4.0 * (k % 4)
        arrays = subject_arrays(seed, height, bmi)
        name = f"subject-{seed:05d}.npz"
        digest = write_npz(root / name, arrays)
        entries.append({"seed": seed, "split": split, "file": name, "sha256": digest, "height_m": height,
                        "bmi": bmi, "female": bool(seed % 2), "sweeps": [SWEEP],
                        "frames": len(arrays[f"{SWEEP}/frame_label"]),
                        "vertebra_frames": int(arrays[f"{SWEEP}/frame_label"].sum())})
    manifest = {"format": "sonoflow-spine-1", "git_revision": "test", "settings": {"size": SIZE, "depth_m": DEPTH_M},
                "subjects": entries}
    (root / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return root


def train_tiny_classifier(root: Path, out: Path) -> Path:
    """A ResNet18 at 32 x 32 trained two epochs on the training split (enough for these frames)."""
    from operators.levels.classifier import save_weights
    from operators.levels.dataset import load_frames
    from operators.levels.train import TrainConfig, fit

    cfg = TrainConfig(arch="resnet18", epochs=2, batch_size=32, threads=1, seed=0)
    model, _, _ = fit(load_frames(root, "train"), None, cfg, None, SIZE)
    train_seeds = sorted({int(s) for s in load_frames(root, "train").subjects})
    save_weights(model, out, {"arch": "resnet18", "input_size": SIZE,
                              "data": {"train_subjects": train_seeds, "val_subjects": []}})
    return out
