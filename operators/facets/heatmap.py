"""Facet joint localisation on the chosen plane: heat-map regression (seed ch. 6.2.8, issue 14 step 5).

The seed regresses heat maps with torchvision's FCN-ResNet101 on a 3-channel input: the image, the
bone probability map and the image gradient along depth.  Here the same input
(:func:`input_channels`: the frame standardised, :func:`operators.facets.bone.bone_probability`,
:func:`operators.facets.bone.depth_gradient`) goes by default into a small U-Net of our own (three
poolings, skip connections, ``width`` channels at full resolution; 0.21 M parameters at width 16).
``arch="fcn_resnet101"`` trains the seed's network itself (torchvision's, one output class, no
pretrained weights: none can be fetched here; 52 M parameters), so the two can be compared on the
same frames and budget; its stride-8 logits are upsampled to the frame by torchvision.

Target: a Gaussian (``sigma_px``) at the joint centre projected into the frame; the loss is the
cross-entropy between the network's spatial softmax and the normalised Gaussian (a heat map as a
distribution over pixels).  Read-out: the arg-max pixel, refined by the soft-argmax of a 5 x 5
window around it.  The pixel goes to the probe frame through the scan geometry the frame was made
with (:func:`pixel_to_probe_m`: trapezoidal lines from a virtual apex) and to the patient frame
through the frame's pose.

Training frames: every facet frame (``frame_label`` 1) of the train split with the joint in its
window (``frame_joint``) as the target; validation on the val split's facet frames, the epoch
with the smallest mean in-plane error (mm) kept.  Augmentation: a flip along the array (the
trapezoid is symmetric) and a shift in depth of up to ``depth_shift_frac`` of the rows, the target
moved with the image.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from operators.facets.bone import DEFAULT_PARAMS, BoneMapParams, bone_probability, depth_gradient
from operators.facets.dataset import FacetDatasetError, load_manifest, load_subject, manifest_sha256, split_entries
from operators.weights import load_state, metadata_path, read_metadata

F64 = NDArray[np.float64]
Progress = Callable[[str], None]
TASK = "facet-heatmap"
ARCHS = ("unet-small", "fcn_resnet50", "fcn_resnet101")
CHANNELS = ["image standardised per frame", "bone probability (operators.facets.bone)", "d image / d depth"]


class HeatmapModelError(ValueError):
    """A weights file or metadata that is not a facet heat-map network; says which and why."""


# --------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class FrameGeometry:
    """How a stored ``size`` x ``size`` frame maps to the probe frame (from a sweep's ``info['probe']``)."""

    aperture_m: float
    apex_distance_m: float  # inf: parallel lines
    depth_m: float
    n_samples: int
    size: int

    @classmethod
    def from_probe(cls, probe: dict[str, Any], size: int) -> FrameGeometry:
        if float(probe.get("steer_deg", 0.0)) != 0.0:
            raise FacetDatasetError(f"steered frames (steer_deg {probe['steer_deg']}) are not mapped")
        return cls(float(probe["aperture_m"]), float(probe["apex_distance_m"]), float(probe["depth_m"]),
                   int(probe["n_samples"]), int(size))

    @property
    def row_spacing_m(self) -> float:
        return self.depth_m / self.size


def pixel_to_probe_m(row: F64 | float, col: F64 | float, g: FrameGeometry) -> tuple[F64, F64]:
    """Probe-frame ``(x along the array, z along the beam)`` of a (sub)pixel of the stored frame.

    Stored column ``c`` of ``size`` is scanline origin ``((c + 0.5) / size - 0.5) * aperture`` (area
    resize of evenly spaced lines); row ``r`` is the display distance ``(r + 0.5) depth / size`` less
    half a sample along the line (sample ``s`` lies ``s * depth / n_samples`` from the face)."""
    r = np.asarray(row, dtype=np.float64)
    c = np.asarray(col, dtype=np.float64)
    x0 = ((c + 0.5) / g.size - 0.5) * g.aperture_m
    d = (r + 0.5) * g.depth_m / g.size - 0.5 * g.depth_m / g.n_samples
    theta = np.arctan(x0 / g.apex_distance_m)
    return x0 + d * np.sin(theta), d * np.cos(theta)


def probe_to_pixel(x_m: F64 | float, z_m: F64 | float, g: FrameGeometry) -> tuple[F64, F64]:
    """The inverse of :func:`pixel_to_probe_m`: every line passes through the apex behind the face."""
    x = np.asarray(x_m, dtype=np.float64)
    z = np.asarray(z_m, dtype=np.float64)
    theta = np.arctan2(x, z + g.apex_distance_m) if math.isfinite(g.apex_distance_m) else np.zeros_like(x)
    x0 = x - z * np.tan(theta)
    d = z / np.cos(theta)
    col = (x0 / g.aperture_m + 0.5) * g.size - 0.5
    row = (d + 0.5 * g.depth_m / g.n_samples) * g.size / g.depth_m - 0.5
    return row, col


def joint_in_probe_m(pose: F64, position_m: F64) -> F64:
    """A patient-frame point in the probe frame of ``pose`` (4 x 4 patient_from_probe): (x, y, z)."""
    return np.asarray(pose[:3, :3].T @ (np.asarray(position_m, dtype=np.float64) - pose[:3, 3]), dtype=np.float64)


def pixel_to_patient_m(row: float, col: float, pose: F64, g: FrameGeometry) -> F64:
    x, z = pixel_to_probe_m(row, col, g)
    return np.asarray(pose[:3, :3] @ np.array([float(x), 0.0, float(z)]) + pose[:3, 3], dtype=np.float64)


# --------------------------------------------------------------------------- input and data


def input_channels(frame: NDArray[np.generic], row_spacing_m: float, bone: BoneMapParams = DEFAULT_PARAMS) -> NDArray[
        np.float32]:
    """The localiser's ``(3, H, W)`` input of one grey frame (:data:`CHANNELS`)."""
    f = np.asarray(frame, dtype=np.float64)
    if f.ndim != 2:
        raise FacetDatasetError(f"a frame is 2-D (rows, cols), got shape {f.shape}")
    sd = float(f.std())
    image = (f - f.mean()) / (sd if sd > 0 else 1.0)
    grad = depth_gradient(f)
    bone_map = bone_probability(f, row_spacing_m, bone) if f.max() > f.min() else np.zeros_like(f)
    return np.stack([image, bone_map, grad * 4.0]).astype(np.float32)  # x4: the gradient's spread near 1


@dataclass(frozen=True, eq=False)
class LocalisationSet:
    """Facet frames with their joint: inputs (n, 3, S, S), target pixel (n, 2) rows/cols, pose, geometry."""

    inputs: NDArray[np.float32]
    target_px: F64
    joint_m: F64  # (n, 3) patient frame
    poses: F64  # (n, 4, 4)
    geometry: list[FrameGeometry]
    subjects: NDArray[np.int64]


def _joint_position(truth: dict[str, Any], name: str, side: str) -> F64:
    for j in truth["facet_centres"]:
        if j["name"] == name and j["side"] == side:
            return np.asarray(j["position_m"], dtype=np.float64)
    raise FacetDatasetError(f"subject {truth.get('seed')}: no facet centre {name} {side}")


def load_localisation_frames(root: Path | str, split: str, bone: BoneMapParams = DEFAULT_PARAMS,
                             stride: int = 1) -> LocalisationSet:
    """Every ``stride``-th facet frame of ``split`` whose joint projects inside the image."""
    size = int(load_manifest(root)["settings"]["size"])
    inputs, targets, joints, poses, geoms, subjects = [], [], [], [], [], []
    for entry in split_entries(root, split):
        subject = load_subject(Path(root) / entry["file"])
        for sweep in subject.sweeps.values():
            g = FrameGeometry.from_probe(sweep.info["probe"], size)
            for k in np.flatnonzero(sweep.frame_label == 1)[::stride]:
                joint = _joint_position(subject.ground_truth, str(sweep.frame_joint[k]), sweep.info["side"])
                p = joint_in_probe_m(sweep.frame_pose[k], joint)
                row, col = probe_to_pixel(p[0], p[2], g)
                if not (0 <= row <= size - 1 and 0 <= col <= size - 1):
                    continue
                inputs.append(input_channels(sweep.frames[k], g.row_spacing_m, bone))
                targets.append((float(row), float(col)))
                joints.append(joint)
                poses.append(sweep.frame_pose[k])
                geoms.append(g)
                subjects.append(subject.seed)
    if not inputs:
        raise FacetDatasetError(f"{root}: no facet frames with the joint in the image in the {split!r} split")
    return LocalisationSet(np.stack(inputs), np.asarray(targets), np.asarray(joints), np.asarray(poses), geoms,
                           np.asarray(subjects, dtype=np.int64))


# --------------------------------------------------------------------------- network


def build_heatmap_network(width: int = 16, arch: str = "unet-small") -> Any:
    """3 channels in, one heat-map logit per pixel out (input size divisible by 8): the small U-Net
    (``width`` channels at full resolution), or torchvision's FCN (``fcn_resnet50`` / ``fcn_resnet101``)."""
    import torch
    from torch import nn

    if arch not in ARCHS:
        raise HeatmapModelError(f"unknown heat-map architecture {arch!r}; one of {', '.join(ARCHS)}")
    if arch != "unet-small":
        from operators.torchvision_compat import import_torchvision

        fcn = getattr(import_torchvision().models.segmentation, arch)(weights=None, weights_backbone=None,
                                                                      num_classes=1, aux_loss=False)

        class FcnHeatmap(nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.fcn = fcn

            def forward(self, x: torch.Tensor) -> torch.Tensor:
                return self.fcn(x)["out"][:, 0]

        return FcnHeatmap()

    def block(cin: int, cout: int) -> nn.Sequential:
        return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(),
                             nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU())

    class SmallUNet(nn.Module):
        def __init__(self, w: int) -> None:
            super().__init__()
            self.e1, self.e2, self.e3, self.mid = block(3, w), block(w, 2 * w), block(2 * w, 4 * w), block(4 * w, 4 * w)
            self.d3, self.d2, self.d1 = block(8 * w, 2 * w), block(4 * w, w), block(2 * w, w)
            self.pool = nn.MaxPool2d(2)
            self.up = nn.Upsample(scale_factor=2, mode="nearest")
            self.head = nn.Conv2d(w, 1, 1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            a = self.e1(x)
            b = self.e2(self.pool(a))
            c = self.e3(self.pool(b))
            m = self.mid(self.pool(c))
            c = self.d3(torch.cat([self.up(m), c], 1))
            b = self.d2(torch.cat([self.up(c), b], 1))
            a = self.d1(torch.cat([self.up(b), a], 1))
            return self.head(a)[:, 0]

    if width < 2:
        raise HeatmapModelError(f"width must be at least 2, got {width}")
    return SmallUNet(width)


def gaussian_targets(target_px: Any, size: int, sigma_px: float) -> Any:
    """(n, size, size) Gaussians at ``target_px`` (n, 2) rows/cols, each summing to 1 (torch)."""
    import torch

    grid = torch.arange(size, dtype=torch.float32)
    dr = (grid.view(1, size, 1) - target_px[:, 0].view(-1, 1, 1)) ** 2
    dc = (grid.view(1, 1, size) - target_px[:, 1].view(-1, 1, 1)) ** 2
    g = torch.exp(-(dr + dc) / (2 * sigma_px ** 2))
    return g / g.sum(dim=(1, 2), keepdim=True).clamp_min(1e-12)


def decode(logits: NDArray[np.float32] | Any, window: int = 2) -> F64:
    """(n, 2) sub-pixel rows/cols: the arg-max refined by the softmax-weighted mean of its
    ``2 window + 1`` square (clipped at the border)."""
    z = np.asarray(logits, dtype=np.float64)
    n, h, w = z.shape
    out = np.empty((n, 2))
    for i in range(n):
        r, c = np.unravel_index(int(np.argmax(z[i])), (h, w))
        r0, r1, c0, c1 = max(0, r - window), min(h, r + window + 1), max(0, c - window), min(w, c + window + 1)
        patch = z[i, r0:r1, c0:c1]
        p = np.exp(patch - patch.max())
        p /= p.sum()
        rr, cc = np.mgrid[r0:r1, c0:c1]
        out[i] = (float((p * rr).sum()), float((p * cc).sum()))
    return out


def predict_pixels(model: Any, inputs: NDArray[np.float32], batch: int = 64) -> F64:
    """(n, 2) rows/cols of the joint in each (n, 3, S, S) input."""
    import torch

    model.eval()
    outs = []
    with torch.no_grad():
        for a in range(0, len(inputs), batch):
            outs.append(model(torch.from_numpy(np.ascontiguousarray(inputs[a:a + batch]))).numpy())
    return decode(np.concatenate(outs)) if outs else np.empty((0, 2))


def in_plane_errors_mm(pred_px: F64, data: LocalisationSet) -> F64:
    """Distance in the image plane (mm) between predicted and target pixels, through each frame's geometry."""
    out = np.empty(len(pred_px))
    for i, g in enumerate(data.geometry):
        xp, zp = pixel_to_probe_m(pred_px[i, 0], pred_px[i, 1], g)
        xt, zt = pixel_to_probe_m(data.target_px[i, 0], data.target_px[i, 1], g)
        out[i] = 1000 * math.hypot(float(xp - xt), float(zp - zt))
    return out


# --------------------------------------------------------------------------- training


@dataclass(frozen=True)
class HeatmapTrainConfig:
    arch: str = "unet-small"
    width: int = 16  # the U-Net's; unused by the FCNs
    epochs: int = 12
    batch_size: int = 32
    lr: float = 1e-3  # the seed's initial rate
    lr_step_epochs: int = 5
    lr_gamma: float = 0.3
    sigma_px: float = 1.5
    seed: int = 0
    threads: int = 1
    flip: bool = True
    depth_shift_frac: float = 0.15
    stride: int = 1  # every stride-th facet frame (neighbours are 0.8 mm apart and look alike)

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or not self.lr > 0 or self.width < 2 or not self.sigma_px > 0:
            raise FacetDatasetError("epochs, batch size, width >= 2, a positive learning rate and sigma are needed")
        if self.stride < 1:
            raise FacetDatasetError(f"stride must be at least 1, got {self.stride}")
        if self.arch not in ARCHS:
            raise FacetDatasetError(f"unknown heat-map architecture {self.arch!r}; one of {', '.join(ARCHS)}")


def quick_heatmap_config(seed: int = 0) -> HeatmapTrainConfig:
    """Width 8, 12 epochs at 0.003 (0.0009 from epoch 9): the tests' round trip on a quick set's few hundred
    facet frames (4 epochs gave 15 mm on the validation frames; a minute or two on one core)."""
    return HeatmapTrainConfig(width=8, epochs=12, lr=3e-3, lr_step_epochs=8, seed=seed, stride=1)


def _augment(x: Any, t: Any, cfg: HeatmapTrainConfig, generator: Any) -> tuple[Any, Any]:
    import torch

    n, _, h, w = x.shape
    t = t.clone()
    if cfg.flip:
        flip = torch.rand(n, generator=generator) < 0.5
        x = torch.where(flip.view(-1, 1, 1, 1), torch.flip(x, dims=(3,)), x)
        t[:, 1] = torch.where(flip, (w - 1) - t[:, 1], t[:, 1])
    limit = int(cfg.depth_shift_frac * h)
    if limit >= 1:
        shifts = torch.randint(-limit, limit + 1, (n,), generator=generator)
        shifts = torch.clamp(shifts, -t[:, 0].floor().long(), (h - 1 - t[:, 0]).floor().long())  # keep it inside
        rows = torch.arange(h).view(1, h) - shifts.view(n, 1)
        valid = (rows >= 0) & (rows < h)
        index = rows.clamp(0, h - 1).view(n, 1, h, 1).expand(-1, x.shape[1], -1, w)
        x = torch.gather(x, 2, index) * valid.view(n, 1, h, 1).to(x.dtype)
        t[:, 0] = t[:, 0] + shifts.to(t.dtype)
    return x, t


def fit_heatmap(train: LocalisationSet, val: LocalisationSet, cfg: HeatmapTrainConfig,
                progress: Progress | None = None) -> tuple[Any, list[dict[str, Any]], int]:
    """Train a fresh network; return it at its best validation epoch (mean in-plane mm), the history, that epoch."""
    import torch

    from operators.levels.train import _Deterministic

    say = progress or (lambda _: None)
    size = int(train.inputs.shape[-1])
    with _Deterministic(cfg.seed, cfg.threads):
        model = build_heatmap_network(cfg.width, cfg.arch)
        optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        schedule = torch.optim.lr_scheduler.StepLR(optimiser, step_size=cfg.lr_step_epochs, gamma=cfg.lr_gamma)
        x_all = torch.from_numpy(train.inputs)
        t_all = torch.from_numpy(train.target_px.astype(np.float32))
        generator = torch.Generator().manual_seed(cfg.seed)
        history: list[dict[str, Any]] = []
        best_state: dict[str, Any] | None = None
        best_err, best_epoch = math.inf, 0
        n_batches = math.ceil(len(t_all) / cfg.batch_size)
        for epoch in range(1, cfg.epochs + 1):
            start = time.perf_counter()
            lr = float(optimiser.param_groups[0]["lr"])
            model.train()
            order = torch.randperm(len(t_all), generator=generator)
            total = 0.0
            for b in range(n_batches):
                idx = order[b * cfg.batch_size:(b + 1) * cfg.batch_size]
                x, t = _augment(x_all[idx], t_all[idx], cfg, generator)
                target = gaussian_targets(t, size, cfg.sigma_px)
                optimiser.zero_grad()
                logits = model(x)
                logp = torch.log_softmax(logits.flatten(1), dim=1)
                loss = -(target.flatten(1) * logp).sum(1).mean()
                loss.backward()
                optimiser.step()
                total += float(loss.detach()) * len(idx)
            schedule.step()
            err = in_plane_errors_mm(predict_pixels(model, val.inputs), val)
            row = {"epoch": epoch, "lr": lr, "train_loss": total / len(t_all), "val_mean_mm": float(err.mean()),
                   "val_median_mm": float(np.median(err)), "val_within_5mm": float((err <= 5.0).mean()),
                   "wall_s": round(time.perf_counter() - start, 2)}
            history.append(row)
            if row["val_mean_mm"] < best_err:
                best_err, best_epoch = row["val_mean_mm"], epoch
                best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            say(f"epoch {epoch}/{cfg.epochs} (lr {lr:.1e}): train loss {row['train_loss']:.3f}, val in-plane "
                f"{row['val_mean_mm']:.2f} mm (median {row['val_median_mm']:.2f}, within 5 mm "
                f"{row['val_within_5mm']:.2f}) ({row['wall_s']:.0f} s)")
        assert best_state is not None
        model.load_state_dict(best_state)
        model.eval()
    return model, history, best_epoch


def mean_offset_px(data: LocalisationSet) -> tuple[float, float]:
    """The training joints' mean probe-frame (x, z) in metres: the trivial in-plane baseline's answer."""
    xs, zs = [], []
    for (r, c), g in zip(data.target_px, data.geometry, strict=True):
        x, z = pixel_to_probe_m(r, c, g)
        xs.append(float(x))
        zs.append(float(z))
    return float(np.mean(xs)), float(np.mean(zs))


def train_heatmap_and_save(root: Path, out: Path, cfg: HeatmapTrainConfig,
                           progress: Progress | None = None) -> dict[str, Any]:
    """Train on ``root``'s train split, select on val, write ``out`` (.pt) and ``out.json``."""
    import torch

    from operators.levels.classifier import save_weights
    from operators.levels.dataset import git_revision
    from operators.levels.train import cpu_model

    revision = git_revision()
    say = progress or (lambda _: None)
    start = time.perf_counter()
    manifest = load_manifest(root)
    bone = BoneMapParams()
    train = load_localisation_frames(root, "train", bone, cfg.stride)
    val = load_localisation_frames(root, "val", bone, cfg.stride)
    name = f"U-Net width {cfg.width}" if cfg.arch == "unet-small" else cfg.arch
    say(f"{name}: {len(train.target_px)} training facet frames of "
        f"{len(set(train.subjects.tolist()))} subjects, {len(val.target_px)} validation; inputs in "
        f"{time.perf_counter() - start:.0f} s; {cfg.threads} threads, {cpu_model()}")
    model, history, best_epoch = fit_heatmap(train, val, cfg, say)
    best = history[best_epoch - 1]
    mean_x, mean_z = mean_offset_px(train)
    meta = {
        "task": TASK, "arch": cfg.arch, "width": cfg.width, "input_size": int(train.inputs.shape[-1]),
        "channels": CHANNELS, "bone_map": asdict(bone), "train_config": asdict(cfg), "seed": cfg.seed,
        "n_parameters": int(sum(p.numel() for p in model.parameters())),
        "train_mean_joint_probe_m": {"x": mean_x, "z": mean_z},
        "data": {"path": str(root), "manifest_sha256": manifest_sha256(root), "dataset_seed": manifest["seed"],
                 "generated_at": manifest["git_revision"], "settings": manifest["settings"],
                 "train_subjects": sorted(set(train.subjects.tolist())),
                 "val_subjects": sorted(set(val.subjects.tolist())),
                 "train_frames": len(train.target_px), "val_frames": len(val.target_px)},
        "best_epoch": best_epoch,
        "metrics": {k: best[k] for k in ("val_mean_mm", "val_median_mm", "val_within_5mm")},
        "history": history, "git_revision": revision, "cpu": cpu_model(), "torch": torch.__version__,
        "wall_s": round(time.perf_counter() - start, 1),
    }
    return save_weights(model, out, meta)


def load_heatmap_model(path: Path | str) -> tuple[Any, dict[str, Any]]:
    """The U-Net and metadata of ``WEIGHTS.pt`` + ``WEIGHTS.json`` from :func:`train_heatmap_and_save`, checked."""
    path = Path(path)
    hint = f"sonoflow train facets --task heatmap --data DIR --out {path}"
    meta = read_metadata(path, HeatmapModelError, train_hint=hint, require_sha256=True)
    if meta.get("task") != TASK:
        raise HeatmapModelError(f"{metadata_path(path)}: task {meta.get('task')!r}, expected {TASK!r} (a facet "
                                "heat-map network; a frame classifier is task 'facet-frame')")
    arch = str(meta.get("arch", "unet-small"))
    model = build_heatmap_network(int(meta["width"]), arch)
    try:
        model.load_state_dict(load_state(path, HeatmapModelError))
    except (RuntimeError, KeyError) as exc:
        raise HeatmapModelError(f"{path}: does not fit {arch} width {meta['width']}: "
                                f"{str(exc).splitlines()[0]}") from exc
    model.eval()
    return model, meta


def localise(model: Any, frame: NDArray[np.generic], pose: F64, g: FrameGeometry,
             bone: BoneMapParams = DEFAULT_PARAMS) -> tuple[F64, tuple[float, float]]:
    """The joint in one frame: its patient-frame position (3,) and its (row, col) in the frame."""
    px = predict_pixels(model, input_channels(frame, g.row_spacing_m, bone)[None])[0]
    return pixel_to_patient_m(float(px[0]), float(px[1]), pose, g), (float(px[0]), float(px[1]))
