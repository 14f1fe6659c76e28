"""The multi-stage temporal convolutional network of seed ch. 6.2.7 (MS-TCN, Farha and Gall 2019).

Each stage: a 1x1 convolution to 32 channels, 9 dilated residual layers (kernel 3, dilation 1, 2,
4 .. 256: a 3-tap dilated convolution, ReLU, 1x1 convolution, dropout 0.5, added to the input),
and a 1x1 convolution to the classes. Stage 1 reads the signal (1 or 2 channels); each later stage
reads the softmax of the stage before and refines it. The loss is the cross-entropy summed over the
stages (seed: cross-entropy, Adam, learning rate 0.0005, batch 1); the reference MS-TCN adds a
smoothing term (0.15 x the truncated MSE of log-probability differences), here off by default and
available as ``smoothing_weight``. The prediction is the last stage's.

Weights are a ``state_dict`` (``torch.save``) with a JSON beside it holding the architecture, the
class list and the signals the network reads, plus whatever the training command adds (seed,
data, epochs, metrics, git revision); :func:`load_tcn` refuses a file whose JSON does not match.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn
from torch.nn import functional as F

from operators.levels.labels import CLASSES, NUM_CLASSES, SIGNAL_CHANNELS
from operators.weights import metadata_path, read_metadata

FloatArray = NDArray[np.float32]
IntArray = NDArray[np.int64]

FORMAT = "sonoflow-ms-tcn/1"
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
BLANK = "blank"
"""The position-only mode: one constant zero channel as long as the sweep (what a network learns
from where it is along the sequence alone, the trivial baseline of ``sonoflow evaluate spine``)."""
MODE_CHANNELS: dict[str, tuple[str, ...]] = {**SIGNAL_CHANNELS, BLANK: ("zeros",)}
"""The channels each mode's network reads: the level modes and the position-only baseline."""


class TcnError(ValueError):
    """Training data, an input signal or a weights file the network cannot use."""


@dataclass(frozen=True)
class TcnArchitecture:
    in_channels: int = 2
    num_classes: int = NUM_CLASSES
    stages: int = 3
    layers: int = 9
    channels: int = 32
    dropout: float = 0.5


def dilated_conv3(x: torch.Tensor, conv: nn.Conv1d) -> torch.Tensor:
    """``conv(x)`` for a kernel-3 dilated ``Conv1d`` with padding = dilation, as one 1x1 convolution
    over the three shifted copies of the input: the same sums, but torch's CPU path for a dilated
    convolution (``slow_conv_dilated2d``) cost 3x as much at N = 240."""
    d = int(conv.dilation[0])
    n = x.shape[-1]
    padded = F.pad(x, (d, d))
    taps = torch.stack([padded[:, :, k * d:k * d + n] for k in range(3)], dim=2).reshape(x.shape[0], -1, n)
    return F.conv1d(taps, conv.weight.reshape(conv.out_channels, -1, 1), conv.bias)


class _DilatedResidual(nn.Module):
    def __init__(self, dilation: int, channels: int, dropout: float) -> None:
        super().__init__()
        self.conv_dilated = nn.Conv1d(channels, channels, 3, padding=dilation, dilation=dilation)
        self.conv_1x1 = nn.Conv1d(channels, channels, 1)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(dilated_conv3(x, self.conv_dilated))
        return x + self.dropout(self.conv_1x1(out))


class _Stage(nn.Module):
    def __init__(self, in_channels: int, arch: TcnArchitecture) -> None:
        super().__init__()
        self.conv_in = nn.Conv1d(in_channels, arch.channels, 1)
        self.layers = nn.ModuleList(_DilatedResidual(2**i, arch.channels, arch.dropout) for i in range(arch.layers))
        self.conv_out = nn.Conv1d(arch.channels, arch.num_classes, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv_in(x)
        for layer in self.layers:
            out = layer(out)
        return torch.as_tensor(self.conv_out(out))


class MultiStageTcn(nn.Module):
    """(batch, channels, N) signal -> (stages, batch, classes, N) logits."""

    def __init__(self, arch: TcnArchitecture) -> None:
        super().__init__()
        self.arch = arch
        self.stages = nn.ModuleList(
            [_Stage(arch.in_channels, arch)] + [_Stage(arch.num_classes, arch) for _ in range(arch.stages - 1)]
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outputs = []
        out = x
        for k, stage in enumerate(self.stages):
            out = stage(out if k == 0 else F.softmax(out, dim=1))
            outputs.append(out)
        return torch.stack(outputs)


def tcn_loss(logits: torch.Tensor, labels: torch.Tensor, smoothing_weight: float = 0.0) -> torch.Tensor:
    """Cross-entropy summed over stages (+ the reference MS-TCN's smoothing term when weighted)."""
    total = logits.new_zeros(())
    for stage_logits in logits:  # (batch, classes, N)
        total = total + F.cross_entropy(stage_logits, labels)
        if smoothing_weight > 0.0 and stage_logits.shape[-1] > 1:
            log_p = F.log_softmax(stage_logits, dim=1)
            diff = log_p[:, :, 1:] - log_p.detach()[:, :, :-1]
            total = total + smoothing_weight * torch.clamp(diff**2, min=0, max=16).mean()
    return total


@dataclass
class TrainMetrics:
    epochs: int
    loss: list[float] = field(default_factory=list)
    """Mean training loss per epoch."""
    train_accuracy: float = math.nan
    """Per-position accuracy on the training sequences after training (eval mode)."""
    validation_accuracy: list[float] = field(default_factory=list)
    """Per-position accuracy on the validation sequences after each epoch (if given)."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


Sequences = Sequence[tuple[np.ndarray, np.ndarray]]


def _check_sequences(sequences: Sequences, in_channels: int | None, num_classes: int, what: str) -> int:
    if not sequences:
        raise TcnError(f"no {what} sequences")
    for j, (x, y) in enumerate(sequences):
        x, y = np.asarray(x), np.asarray(y)
        if x.ndim != 2 or y.ndim != 1 or x.shape[1] != y.shape[0] or x.shape[1] < 1:
            raise TcnError(f"{what} sequence {j}: signal {x.shape} and labels {y.shape} must be (C, N) and (N,)")
        if in_channels is None:
            in_channels = x.shape[0]
        if x.shape[0] != in_channels:
            raise TcnError(f"{what} sequence {j} has {x.shape[0]} channels, expected {in_channels}")
        if not np.all(np.isfinite(x)):
            raise TcnError(f"{what} sequence {j} has non-finite samples")
        if y.min() < 0 or y.max() >= num_classes:
            raise TcnError(f"{what} sequence {j}: labels {y.min()}..{y.max()} outside 0..{num_classes - 1}")
    assert in_channels is not None
    return in_channels


def _tensor(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))[None]


def accuracy(model: MultiStageTcn, sequences: Sequences) -> float:
    """Fraction of positions whose predicted class is the label (last stage, eval mode)."""
    hits = total = 0
    for x, y in sequences:
        pred = tcn_classes(model, np.asarray(x))
        hits += int(np.sum(pred == np.asarray(y)))
        total += len(y)
    return hits / total if total else math.nan


def _random_crop(x: Any, y: Any, crop_max: int, rng: np.random.Generator) -> tuple[Any, Any]:
    """``x`` (1, C, N) and ``y`` (1, N) with each end cut by 1..crop_max samples with probability
    1/2 (always keeping at least half the sequence)."""
    n = int(y.shape[-1])
    cut = min(crop_max, n // 4)
    head = int(rng.integers(1, cut + 1)) if cut and rng.random() < 0.5 else 0
    tail = int(rng.integers(1, cut + 1)) if cut and rng.random() < 0.5 else 0
    return x[..., head:n - tail], y[..., head:n - tail]


def train_tcn(
    sequences: Sequences,
    *,
    epochs: int,
    seed: int,
    learning_rate: float = 5e-4,
    architecture: TcnArchitecture | None = None,
    smoothing_weight: float = 0.0,
    validation: Sequences = (),
    progress: Callable[[int, float, float | None], None] | None = None,
    crop_max: int = 0,
) -> tuple[MultiStageTcn, TrainMetrics]:
    """Train an MS-TCN on ``(signal (C, N) float32, labels (N,) int)`` sequences, one per step.

    Deterministic for a seed (torch's generator for the weights and dropout, numpy's for the
    order of the sequences each epoch and the crops) on a given machine and thread count.
    ``progress(epoch, mean loss, validation accuracy or None)`` is called after each epoch.
    ``crop_max``: each step, each end of the sequence is, with probability 1/2, cut by 1 to
    ``crop_max`` samples, so the network cannot learn where the levels are from where the sequence
    starts or ends (a sweep that begins or stops elsewhere); 0: whole sequences.
    """
    if epochs < 1:
        raise TcnError(f"epochs must be at least 1, got {epochs}")
    if crop_max < 0:
        raise TcnError(f"crop_max must be at least 0, got {crop_max}")
    base = architecture or TcnArchitecture()
    in_channels = _check_sequences(sequences, None, base.num_classes, "training")
    if validation:
        _check_sequences(validation, in_channels, base.num_classes, "validation")
    arch = TcnArchitecture(**{**asdict(base), "in_channels": in_channels})
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = MultiStageTcn(arch)
    optimiser = torch.optim.Adam(model.parameters(), lr=learning_rate)
    data = [(_tensor(np.asarray(x)), torch.from_numpy(np.asarray(y, dtype=np.int64))[None]) for x, y in sequences]
    metrics = TrainMetrics(epochs=epochs)
    for epoch in range(epochs):
        model.train()
        losses = []
        for j in rng.permutation(len(data)):
            x, y = data[j]
            if crop_max:
                x, y = _random_crop(x, y, crop_max, rng)
            optimiser.zero_grad()
            loss = tcn_loss(model(x), y, smoothing_weight)
            loss.backward()
            optimiser.step()
            losses.append(float(loss.detach()))
        metrics.loss.append(float(np.mean(losses)))
        val = accuracy(model, validation) if validation else None
        if val is not None:
            metrics.validation_accuracy.append(val)
        if progress is not None:
            progress(epoch, metrics.loss[-1], val)
    model.eval()
    metrics.train_accuracy = accuracy(model, sequences)
    return model, metrics


def tcn_probabilities(model: MultiStageTcn, signal: np.ndarray) -> FloatArray:
    """Class probabilities (classes, N) of the last stage for one (C, N) signal."""
    x = np.asarray(signal, dtype=np.float32)
    if x.ndim != 2 or x.shape[0] != model.arch.in_channels:
        raise TcnError(f"signal has shape {x.shape}; this network reads ({model.arch.in_channels}, N)")
    if x.shape[1] == 0:
        return np.zeros((model.arch.num_classes, 0), np.float32)
    if not np.all(np.isfinite(x)):
        raise TcnError("signal has non-finite samples")
    was_training = model.training
    model.eval()
    with torch.inference_mode():
        logits = model(_tensor(x))[-1, 0]
        probs = F.softmax(logits, dim=0).numpy()
    model.train(was_training)
    return np.asarray(probs, dtype=np.float32)


def tcn_classes(model: MultiStageTcn, signal: np.ndarray) -> IntArray:
    """The predicted class at each position of one (C, N) signal."""
    return np.asarray(np.argmax(tcn_probabilities(model, signal), axis=0), dtype=np.int64)


def shipped_weights(signals: str) -> Path:
    """The shipped network of a mode (``weights/tcn-MODE.pt``, made by ``sonoflow train tcn``): what
    ``LevelFusion`` loads for ``method: tcn`` without ``weights``."""
    return WEIGHTS_DIR / f"tcn-{signals}.pt"


def save_tcn(model: MultiStageTcn, path: str | Path, *, signals: str,
             metadata: Mapping[str, Any] | None = None) -> Path:
    """Write the weights to ``path`` and the JSON beside it; returns the JSON's path.

    ``signals``: the mode the network reads (a key of ``MODE_CHANNELS``: image, force, fusion, or
    blank for the position-only baseline).
    """
    if signals not in MODE_CHANNELS:
        raise TcnError(f"signals must be one of {', '.join(MODE_CHANNELS)}, got {signals!r}")
    if len(MODE_CHANNELS[signals]) != model.arch.in_channels:
        raise TcnError(f"signals {signals!r} has {len(MODE_CHANNELS[signals])} channels, the network reads "
                       f"{model.arch.in_channels}")
    weights = Path(path)
    weights.parent.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), weights)
    meta = {
        "format": FORMAT,
        "architecture": asdict(model.arch),
        "classes": list(CLASSES),
        "signals": signals,
        "channels": list(MODE_CHANNELS[signals]),
        **dict(metadata or {}),
    }
    out = metadata_path(weights)
    out.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return out


def load_tcn(path: str | Path) -> tuple[MultiStageTcn, dict[str, Any]]:
    """The network saved at ``path`` (in eval mode) and its JSON; a clear error for a bad pair."""
    weights = Path(path)
    meta_file = metadata_path(weights)
    meta = read_metadata(weights, TcnError, train_hint="sonoflow train tcn --help")
    if meta.get("format") != FORMAT:
        raise TcnError(f"{meta_file}: format is {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("classes") != list(CLASSES):
        raise TcnError(f"{meta_file}: classes {meta.get('classes')} differ from this version's {list(CLASSES)}")
    try:
        arch = TcnArchitecture(**meta["architecture"])
    except (KeyError, TypeError) as exc:
        raise TcnError(f"{meta_file}: bad architecture ({exc})") from exc
    model = MultiStageTcn(arch)
    try:
        state = torch.load(weights, map_location="cpu", weights_only=True)
        model.load_state_dict(state)
    except Exception as exc:  # torch raises RuntimeError/UnpicklingError/EOFError for a bad file
        raise TcnError(f"{weights}: weights do not load into the network its JSON describes "
                       f"({type(exc).__name__}: {exc})") from exc
    model.eval()
    return model, meta
