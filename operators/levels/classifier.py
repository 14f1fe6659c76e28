"""Per-frame probability that a spinous process is under the probe (seed ch. 6.2.6).

The seed compared ResNet18, DenseNet121 and VGG11-BN (Table 6.2); the definitions are torchvision's
(``weights=None``, two classes; ImageNet weights cannot be downloaded here, a local state_dict can
be given as the starting point).  The grey frame is standardised per frame and replicated to three
channels, rather than adapting the first convolution: the networks stay exactly torchvision's, so
an ImageNet state_dict loads unchanged, and the extra cost is the first layer's two more input
planes (about 2 % of ResNet18's work).  The vertebra
probability is the softmax of the second logit (class 1 = vertebra, as the seed's labels).

Frames are resized to the model's input size with :func:`operators.levels.dataset.resize_frame`, the
same function that made the training set.  The weights file (a state_dict ``.pt``) has a JSON beside
it (``WEIGHTS.json``) naming the architecture, input size and training run; the operator refuses to
start on a missing file, a missing or mismatched JSON, or a state_dict of another architecture.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from operators.weights import file_sha256, load_state, metadata_path, read_metadata
from sonoflow.errors import MessageError
from sonoflow.messages import Image, Sample, array_from_image, header, message_class, stamp_ns_of
from sonoflow.operator import Context, Operator, Yields

ARCHS: tuple[str, ...] = ("resnet18", "densenet121", "vgg11_bn")
FRAME_STD_FLOOR = 0.02
"""Standard deviation (of grey/255) below which a frame is not scaled up: a blank frame stays flat."""
INPUT_NORMALISATION = "per_frame"
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "resnet18-128.pt"
OperatorStatus: Any = message_class("sonoflow_msgs/msg/OperatorStatus")


class ClassifierError(ValueError):
    """A weights file, its metadata or an input frame the classifier cannot use; says which and why."""


def _torch() -> Any:
    import torch

    return torch


def build_network(arch: str) -> Any:
    """torchvision's ``arch`` with a 2-class head and random weights."""
    from operators.torchvision_compat import import_torchvision

    if arch not in ARCHS:
        raise ClassifierError(f"unknown architecture {arch!r}; one of {', '.join(ARCHS)}")
    tv = import_torchvision()
    return getattr(tv.models, arch)(weights=None, num_classes=2)


def _grey_to_imagenet(x: Any) -> Any:
    """(N, H, W) uint8 -> (N, 3, H, W) float: each frame standardised (its own mean and standard
    deviation) and the grey plane replicated.  Per-frame standardisation removes what the session's
    gain and dynamic range do to the grey levels (an offset and a scale), which a network trained on
    a few subjects otherwise takes for anatomy (a new subject's frames all fell in one class)."""
    torch = _torch()
    grey = x.to(torch.float32) / 255.0
    mean = grey.mean(dim=(1, 2), keepdim=True)
    std = grey.std(dim=(1, 2), keepdim=True).clamp_min(FRAME_STD_FLOOR)
    return ((grey - mean) / std).unsqueeze(1).expand(-1, 3, -1, -1)


def build_model(arch: str, *, init_weights: Path | str | None = None) -> Any:
    """The classifier network; ``init_weights``: a local (ImageNet) state_dict for every layer but the
    head, which keeps its random 2-class init."""
    net = build_network(arch)
    if init_weights is not None:
        torch = _torch()
        path = Path(init_weights)
        if not path.is_file():
            raise ClassifierError(f"{path}: no such initial weights file")
        state = torch.load(path, map_location="cpu", weights_only=True)
        own = net.state_dict()
        usable = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
        missing = [k for k in own if k not in usable and not _is_head(arch, k)]
        if missing:
            raise ClassifierError(f"{path}: not a {arch} state_dict ({len(missing)} layers missing or of another "
                                  f"shape, first {missing[0]!r})")
        net.load_state_dict(usable, strict=False)
    return net


def _is_head(arch: str, key: str) -> bool:
    return key.startswith({"resnet18": "fc.", "densenet121": "classifier.", "vgg11_bn": "classifier.6."}[arch])


def to_input(frames: NDArray[np.uint8] | Sequence[NDArray[np.uint8]], size: int) -> NDArray[np.uint8]:
    """Frames of any size as an (N, size, size) uint8 batch (resized as the training set was)."""
    from operators.levels.dataset import resize_frame

    if isinstance(frames, np.ndarray) and frames.ndim == 3 and frames.shape[1:] == (size, size):
        return np.ascontiguousarray(frames, dtype=np.uint8)
    return np.stack([resize_frame(np.asarray(f), size) for f in frames]) if len(frames) else \
        np.zeros((0, size, size), np.uint8)


def predict(model: Any, frames: NDArray[np.uint8] | Sequence[NDArray[np.uint8]], *, size: int,
            batch_size: int = 64, channels_last: bool = False) -> NDArray[np.float64]:
    """P(vertebra) per frame: the softmax of the vertebra logit, in eval mode, without gradients."""
    torch = _torch()
    batch = to_input(frames, size)
    model.eval()
    out = []
    with torch.inference_mode():
        for start in range(0, len(batch), batch_size):
            x = _grey_to_imagenet(torch.from_numpy(batch[start:start + batch_size]))
            if channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            logits = model(x)
            out.append(torch.softmax(logits.float(), dim=1)[:, 1].double().numpy())
    return np.concatenate(out) if out else np.zeros(0)


# --------------------------------------------------------------------------- weights files


STORES = ("float32", "float16", "int8")


def _stored(key: str, tensor: Any, store: str) -> dict[str, Any]:
    """One state_dict entry as stored: float16, or int8 with a float32 scale per output channel
    (dim 0; weights of 2-D and higher; biases and BatchNorm statistics stay float32)."""
    torch = _torch()
    if not tensor.is_floating_point() or store == "float32":
        return {key: tensor.clone()}
    if store == "float16":
        return {key: tensor.half().clone()}
    if tensor.dim() < 2:
        return {key: tensor.clone()}
    flat = tensor.reshape(tensor.shape[0], -1)
    scale = flat.abs().amax(dim=1).clamp_min(1e-12) / 127.0
    q = torch.round(flat / scale[:, None]).clamp(-127, 127).to(torch.int8).reshape(tensor.shape)
    return {key + "::int8": q, key + "::scale": scale.float()}


def restored_state(state: dict[str, Any]) -> dict[str, Any]:
    """The float32 state_dict of a stored one (int8 entries dequantised)."""
    out = {}
    for key, value in state.items():
        if key.endswith("::scale"):
            continue
        if key.endswith("::int8"):
            base = key[: -len("::int8")]
            scale = state[base + "::scale"]
            out[base] = (value.float().reshape(value.shape[0], -1) * scale[:, None]).reshape(value.shape)
        else:
            out[key] = value.float() if value.is_floating_point() else value
    return out


def save_weights(model: Any, path: Path | str, metadata: dict[str, Any], *, store: str = "float32") -> dict[str, Any]:
    """Write the state_dict and ``WEIGHTS.json`` beside it.  ``store``: float32; float16 (half the
    size); int8 with a scale per output channel (a quarter: ResNet18's 11.2 M parameters in 11 MB,
    under the 20 MB the shipped weights may take; dequantised to float32 at load)."""
    torch = _torch()
    if store not in STORES:
        raise ClassifierError(f"unknown weights storage {store!r}; one of {', '.join(STORES)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state: dict[str, Any] = {}
    for k, v in model.state_dict().items():
        state.update(_stored(k, v, store))
    torch.save(state, path)
    meta = {**metadata, "weights_file": path.name, "weights_sha256": file_sha256(path), "dtype": store,
            "bytes": path.stat().st_size}
    metadata_path(path).write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return meta


def load_classifier(path: Path | str) -> tuple[Any, dict[str, Any]]:
    """The model and its metadata from ``WEIGHTS.pt`` + ``WEIGHTS.json``, checked against each other."""
    path = Path(path)
    meta_file = metadata_path(path)
    meta = read_metadata(path, ClassifierError, train_hint=f"sonoflow train classifier --data DIR --out {path}")
    for key in ("arch", "input_size"):
        if key not in meta:
            raise ClassifierError(f"{meta_file}: no {key!r}")
    if meta.get("input_normalisation", INPUT_NORMALISATION) != INPUT_NORMALISATION:
        raise ClassifierError(f"{meta_file}: input normalisation {meta['input_normalisation']!r}, this code feeds "
                              f"{INPUT_NORMALISATION!r}")
    model = build_network(str(meta["arch"]))
    state = load_state(path, ClassifierError)
    try:
        model.load_state_dict(restored_state(state))
    except (RuntimeError, AttributeError, KeyError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ClassifierError(f"{path}: does not fit {meta['arch']}: {first}") from exc
    model.eval()
    return model, meta


# --------------------------------------------------------------------------- int8 inference

PRECISIONS = ("float32", "int8")
QUANT_ENGINE = "fbgemm"
QUANT_SCHEME = ("post-training static, FX graph mode; activations quint8 0..127 per tensor (fbgemm's reduce_range: "
                "no int16 overflow without VNNI) from min/max over calibration frames; weights qint8 per output "
                "channel, symmetric; BatchNorm folded into the convolutions")
CALIBRATION_FRAMES = 64


def calibration_path(weights: Path | str) -> Path:
    """``WEIGHTS.int8.json`` beside ``WEIGHTS.pt``: the activation ranges of the int8 path."""
    return Path(weights).with_suffix(".int8.json")


@contextlib.contextmanager
def _fx_quantization() -> Iterator[None]:
    """torch 2.13 marks FX graph-mode quantization and quantized tensors deprecated (for torchao, not
    installed here) but ships both, with fbgemm's kernels, in core torch.  Only those two warnings are
    silenced, around prepare/convert (the tensor one is a warn-once: later calls stay quiet)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="torch.ao.quantization is deprecated", category=DeprecationWarning)
        warnings.filterwarnings("ignore", message="torch.quantize_per_tensor, torch.quantize_per_channel and other "
                                "quantized tensor creation functions", category=UserWarning)
        yield


def _quant_mapping() -> Any:
    torch = _torch()
    from torch.ao.quantization import MinMaxObserver, PerChannelMinMaxObserver, QConfig, QConfigMapping

    activation = MinMaxObserver.with_args(dtype=torch.quint8, qscheme=torch.per_tensor_affine, quant_min=0,
                                          quant_max=127)
    weight = PerChannelMinMaxObserver.with_args(dtype=torch.qint8, qscheme=torch.per_channel_symmetric)
    return QConfigMapping().set_global(QConfig(activation=activation, weight=weight))


def _observers(prepared: Any) -> dict[str, Any]:
    from torch.ao.quantization import MinMaxObserver

    return {name: m for name, m in prepared.named_modules() if isinstance(m, MinMaxObserver)}


def _prepared(model: Any, size: int) -> Any:
    """``model`` (float32, left unchanged) with an observer at every activation fbgemm quantizes."""
    torch = _torch()
    from torch.ao.quantization.quantize_fx import prepare_fx

    torch.backends.quantized.engine = QUANT_ENGINE
    with _fx_quantization():
        return prepare_fx(copy.deepcopy(model).eval(), _quant_mapping(), (torch.zeros(1, 3, size, size),))


def activation_ranges(model: Any, frames: NDArray[np.uint8], size: int, batch_size: int = 16) -> dict[str, list[float]]:
    """Min and max of every quantized activation over ``frames`` (the float network's, fed as
    :func:`predict` feeds it): all the int8 path needs beyond the weights."""
    torch = _torch()
    prepared = _prepared(model, size)
    batch = to_input(frames, size)
    with torch.no_grad():
        for start in range(0, len(batch), batch_size):
            prepared(_grey_to_imagenet(torch.from_numpy(batch[start:start + batch_size])))
    out = {}
    for name, obs in _observers(prepared).items():
        if not bool(torch.isfinite(obs.min_val)):
            raise ClassifierError(f"observer {name} saw no values (no calibration frames?)")
        out[name] = [float(obs.min_val), float(obs.max_val)]
    return out


def quantize(model: Any, ranges: dict[str, list[float]], size: int) -> Any:
    """The int8 (fbgemm) network of a float32 ``model`` with the stored activation ``ranges``;
    the same ranges give the same network, bit for bit."""
    torch = _torch()
    from torch.ao.quantization.quantize_fx import convert_fx

    prepared = _prepared(model, size)
    observers = _observers(prepared)
    if set(observers) != set(ranges):
        missing = sorted(set(observers) - set(ranges)) or sorted(set(ranges) - set(observers))
        raise ClassifierError(f"activation ranges do not fit this network ({len(observers)} observers, "
                              f"{len(ranges)} ranges; first mismatch {missing[0]!r})")
    for name, (low, high) in ranges.items():
        observers[name].min_val.copy_(torch.tensor(float(low)))
        observers[name].max_val.copy_(torch.tensor(float(high)))
    with _fx_quantization():
        return convert_fx(prepared).eval()


def calibrate(weights: Path | str, data: Path | str, *, frames: int = CALIBRATION_FRAMES) -> dict[str, Any]:
    """Write ``WEIGHTS.int8.json``: activation ranges over ``frames`` frames spread evenly over the
    training subjects of the weights (from their metadata) in cohort ``data``; never test frames."""
    from operators.levels.dataset import git_revision, load_frames, manifest_sha256

    torch = _torch()
    weights = Path(weights)
    model, meta = load_classifier(weights)
    subjects = [int(s) for s in meta.get("data", {}).get("train_subjects", [])]
    if not subjects:
        raise ClassifierError(f"{metadata_path(weights)}: no training subjects to calibrate on")
    train = load_frames(data, seeds=subjects)
    if len(train.labels) < frames:
        raise ClassifierError(f"{data}: {len(train.labels)} frames of subjects {subjects}, fewer than {frames}")
    pick = np.linspace(0, len(train.labels) - 1, frames).round().astype(int)
    size = int(meta["input_size"])
    ranges = activation_ranges(model, train.frames[pick], size)
    out = {"weights_file": weights.name, "weights_sha256": file_sha256(weights), "arch": meta["arch"],
           "input_size": size, "engine": QUANT_ENGINE, "scheme": QUANT_SCHEME,
           "data": {"path": str(data), "manifest_sha256": manifest_sha256(data), "subjects": subjects,
                    "frames": frames, "frame_indices": pick.tolist()},
           "git_revision": git_revision(), "torch": torch.__version__, "ranges": ranges}
    calibration_path(weights).write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
    return out


def load_int8(weights: Path | str, model: Any | None = None, meta: dict[str, Any] | None = None) -> Any:
    """The int8 network of ``weights`` from its ``WEIGHTS.int8.json`` (checked against the weights)."""
    weights = Path(weights)
    if model is None or meta is None:
        model, meta = load_classifier(weights)
    path = calibration_path(weights)
    if not path.is_file():
        raise ClassifierError(f"int8 inference needs {path} (make it with `python -m operators.levels.classifier "
                              f"calibrate --weights {weights} --data COHORT`), or use precision float32")
    try:
        cal = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ClassifierError(f"{path}: not JSON: {exc}") from exc
    if cal.get("weights_sha256") != file_sha256(weights):
        raise ClassifierError(f"{path}: calibrated for other weights than {weights} (sha256 differs)")
    if cal.get("engine") != QUANT_ENGINE or not isinstance(cal.get("ranges"), dict):
        raise ClassifierError(f"{path}: not an {QUANT_ENGINE} calibration with activation ranges")
    return quantize(model, cal["ranges"], int(meta["input_size"]))


# --------------------------------------------------------------------------- operator


class VertebraClassifier(Operator):
    """``image`` (sensor_msgs/Image, mono8 B-mode) in, ``probability`` of a vertebra under the probe out,
    stamped with the frame's stamp.  A frame of another encoding or size is skipped, said on
    ``status`` (and the log) with what was expected: publishing a guess would feed the fusion noise."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        weights: str = Field(str(DEFAULT_WEIGHTS), description="state_dict .pt with its .json beside it")
        threads: int = Field(1, ge=1, le=64, description="torch CPU threads")
        expected_height: int | None = Field(512, ge=8, description="frame rows; None: any size is resized")
        expected_width: int | None = Field(256, ge=8, description="frame columns; None: any size")
        channels_last: bool = Field(False, description="channels-last memory layout for float32 (no faster "
                                                       "here: benchmarks/bench_classifier.py)")
        precision: Literal["float32", "int8"] = Field(
            "float32", description="int8: fbgemm, activation ranges from WEIGHTS.int8.json (about 2.5x faster on "
                                   "the CPU; probabilities within a few 0.01 of float32: docs/levels.md)")

    inputs = {"image": Image}
    outputs = {"probability": Sample, "status": OperatorStatus}

    def setup(self, ctx: Context) -> None:
        torch = _torch()
        torch.set_num_threads(ctx.config.threads)
        self.model, self.meta = load_classifier(ctx.config.weights)
        self.size = int(self.meta["input_size"])
        if ctx.config.precision == "int8":
            self.model = load_int8(ctx.config.weights, self.model, self.meta)
        elif ctx.config.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.skipped = 0
        # One blank frame of the expected size first: the first call initialises OpenCV's resize and
        # fbgemm, and allocates; the network keeps no state, so the outputs do not change.
        cfg = ctx.config
        blank = np.zeros((cfg.expected_height or self.size, cfg.expected_width or self.size), np.uint8)
        predict(self.model, [blank], size=self.size, channels_last=cfg.channels_last and cfg.precision == "float32")
        ctx.log.info("vertebra classifier %s at %dx%d, %s, from %s", self.meta["arch"], self.size, self.size,
                     ctx.config.precision, ctx.config.weights)

    @staticmethod
    def frame_problem(msg: Any, cfg: Any) -> str | None:
        """Why a frame cannot be classified (against the operator's ``Config``), or None."""
        if msg.encoding not in ("mono8", "8UC1"):
            return f"encoding {msg.encoding!r}, expected mono8 B-mode"
        if (cfg.expected_height is not None and msg.height != cfg.expected_height) or \
                (cfg.expected_width is not None and msg.width != cfg.expected_width):
            return (f"size {msg.width}x{msg.height} (width x height), expected "
                    f"{cfg.expected_width}x{cfg.expected_height}")
        return None

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        stamp_ns = stamp_ns_of(msg) or 0
        problem = self.frame_problem(msg, ctx.config)
        pixels = None
        if problem is None:
            try:
                pixels = array_from_image(msg)
            except MessageError as exc:
                problem = str(exc)
        if problem is not None or pixels is None:
            self.skipped += 1
            detail = f"frame at {stamp_ns} ns skipped: {problem}"
            ctx.log.warning("%s (%d skipped)", detail, self.skipped)
            yield "status", OperatorStatus(header=header(stamp_ns, msg.header.frame_id), state="skipped",
                                           detail=detail, skipped=self.skipped)
            return
        p = predict(self.model, [pixels], size=self.size,
                    channels_last=ctx.config.channels_last and ctx.config.precision == "float32")[0]
        yield "probability", Sample(header=header(stamp_ns, msg.header.frame_id), value=float(p))


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m operators.levels.classifier calibrate --weights W.pt --data COHORT``: write W.int8.json."""
    parser = argparse.ArgumentParser(prog="python -m operators.levels.classifier")
    sub = parser.add_subparsers(dest="command", required=True)
    cal = sub.add_parser("calibrate", help="activation ranges of the int8 path, from training frames")
    cal.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    cal.add_argument("--data", type=Path, required=True, help="the cohort the weights were trained on")
    cal.add_argument("--frames", type=int, default=CALIBRATION_FRAMES)
    cal.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    _torch().set_num_threads(args.threads)
    out = calibrate(args.weights, args.data, frames=args.frames)
    print(f"wrote {calibration_path(args.weights)}: {len(out['ranges'])} activation ranges from {args.frames} "
          f"frames of subjects {out['data']['subjects']}")


if __name__ == "__main__":
    main()
