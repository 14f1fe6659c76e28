"""What every augmentation shares: a seeded two-step contract, input checks, the registry, Compose.

Each transform is a frozen dataclass holding its ranges and probability. ``draw(rng)`` draws all its
random parameters at once into a small frozen ``*Params`` dataclass; ``apply(image, mask, params)``
is a pure function of its arguments. Keeping the randomness in one step (MONAI's ``randomize``) is
what makes a draw loggable, replayable and testable: the same seed gives the same bytes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray

Image = NDArray[Any]
Mask = NDArray[Any] | None
NoBonePolicy = Literal["error", "skip"]


class AugmentError(ValueError):
    """Bad input or configuration for an augmentation; the message says what and where."""


class NoBoneError(AugmentError):
    """A physics transform was given an image without a bone label (it needs the bone's position)."""


def check_image(image: NDArray[Any], where: str = "image") -> None:
    """A 2-D grey image of a numeric dtype (uint8, uint16 or float)."""
    if not isinstance(image, np.ndarray) or image.ndim != 2:
        shape = getattr(image, "shape", None)
        raise AugmentError(f"{where}: expected a 2-D grey image (rows = depth), got shape {shape}")
    if image.dtype.kind not in "uif" or image.size == 0:
        raise AugmentError(f"{where}: expected a non-empty numeric image, got dtype {image.dtype}, size {image.size}")


def check_mask(image: NDArray[Any], mask: Mask, where: str = "mask") -> None:
    if mask is None:
        return
    if not isinstance(mask, np.ndarray) or mask.shape != image.shape:
        raise AugmentError(f"{where}: shape {getattr(mask, 'shape', None)} differs from the image's {image.shape}")


def bone_of(mask: Mask, transform: str) -> NDArray[np.bool_]:
    """The bone label as booleans (mask > 0), or NoBoneError saying why ``transform`` cannot run."""
    if mask is None:
        raise NoBoneError(f"{transform}: no bone mask given; it needs the bone's position")
    bone = np.asarray(mask) > 0
    if not bone.any():
        raise NoBoneError(f"{transform}: the bone mask has no bone pixel (no value > 0); it needs the bone's position")
    return bone


def as_float(image: NDArray[Any]) -> NDArray[np.float32]:
    return image.astype(np.float32, copy=False)


def like(result: NDArray[Any], template: NDArray[Any]) -> NDArray[Any]:
    """``result`` cast back to the input's dtype: integers rounded and clipped to their range."""
    if template.dtype.kind in "ui":
        info = np.iinfo(template.dtype)
        return np.clip(np.rint(result), info.min, info.max).astype(template.dtype)
    return result.astype(template.dtype, copy=False)


def uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    """One draw from [lo, hi]; always consumes one number so a fixed range keeps later draws aligned."""
    return float(rng.uniform(bounds[0], bounds[1]))


@dataclass(frozen=True)
class Transform:
    """Base of the transforms: ``p`` is the probability a Compose applies it."""

    name: ClassVar[str] = ""
    needs_bone: ClassVar[bool] = False
    """Physics transforms read the bone's position from the mask; classical ones do not."""
    p: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.p <= 1.0:
            raise AugmentError(f"{self.name}: p={self.p} is not a probability in [0, 1]")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple) and len(value) == 2 and value[0] > value[1]:
                raise AugmentError(f"{self.name}: {f.name}={value} has its lower bound above the upper")
        self.validate()

    def validate(self) -> None:
        """Check ranges (raise AugmentError naming the parameter)."""

    def draw(self, rng: np.random.Generator) -> Any:
        raise NotImplementedError

    def apply(self, image: Image, mask: Mask, params: Any) -> tuple[Image, Mask]:
        raise NotImplementedError

    def __call__(self, image: Image, mask: Mask, rng: np.random.Generator) -> tuple[Image, Mask]:
        """Draw and apply unconditionally (``p`` is Compose's business)."""
        return self.apply(image, mask, self.draw(rng))


def in_range(name: str, param: str, bounds: tuple[float, float], lo: float, hi: float) -> None:
    if bounds[0] < lo or bounds[1] > hi:
        raise AugmentError(f"{name}: {param}={bounds} must lie within [{lo}, {hi}]")


REGISTRY: dict[str, type[Transform]] = {}


def register(cls: type[Transform]) -> type[Transform]:
    REGISTRY[cls.name] = cls
    return cls


def parameters(name: str) -> dict[str, Any]:
    """A transform's configurable parameters with their defaults (ranges are (lo, hi) tuples)."""
    cls = transform_class(name)
    return {f.name: f.default for f in dataclasses.fields(cls)}


def transform_class(name: str) -> type[Transform]:
    import operators.augment  # noqa: F401  (importing the package registers every transform)

    cls = REGISTRY.get(name)
    if cls is None:
        raise AugmentError(f"unknown transform {name!r} (known: {', '.join(sorted(REGISTRY))})")
    return cls


def make_transform(name: str, **overrides: Any) -> Transform:
    """Build ``name`` with some parameters overridden. A range given one number is fixed at it
    (``d_probe_px=60`` -> (60, 60)); a pair sets the range."""
    cls = transform_class(name)
    defaults = parameters(name)
    kwargs: dict[str, Any] = {}
    for key, value in overrides.items():
        if key not in defaults:
            raise AugmentError(f"{name} has no parameter {key!r} (known: {', '.join(defaults)})")
        default = defaults[key]
        try:
            if isinstance(default, tuple):
                values = [float(v) for v in (value if isinstance(value, Sequence) and not isinstance(value, str)
                                             else [value])]
                if len(values) == 1:
                    values *= 2
                if len(values) != 2:
                    raise AugmentError(f"{name}: {key} takes one number or a pair (lo, hi), got {value!r}")
                kwargs[key] = (values[0], values[1])
            elif isinstance(default, bool):
                kwargs[key] = value if isinstance(value, bool) else str(value).lower() in ("1", "true", "yes")
            elif isinstance(default, int):
                kwargs[key] = int(value)
            else:
                kwargs[key] = float(value)
        except (TypeError, ValueError) as exc:
            if isinstance(exc, AugmentError):
                raise
            raise AugmentError(f"{name}: {key}={value!r} is not a number") from exc
    return cls(**kwargs)


@dataclass(frozen=True)
class Draw:
    """One transform's draw inside a Compose: whether it fires, and its parameters."""

    name: str
    applied: bool
    params: Any


@dataclass
class AugmentResult:
    image: Image
    mask: Mask
    applied: list[str] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    """(transform, reason) for each physics transform skipped for want of a bone label."""


@dataclass(frozen=True)
class Compose:
    """Transforms applied in order, each with its probability; one ``draw`` for all of them.

    Every child draws its parameters whether it fires or not, so changing one probability never
    changes another transform's draws. ``on_no_bone`` says what a physics transform does when the
    mask has no bone: ``error`` raises NoBoneError, ``skip`` leaves the image as it is and records why.
    """

    transforms: tuple[Transform, ...]
    on_no_bone: NoBonePolicy = "error"

    def __post_init__(self) -> None:
        if self.on_no_bone not in ("error", "skip"):
            raise AugmentError(f"on_no_bone={self.on_no_bone!r}: expected 'error' or 'skip'")

    @classmethod
    def from_names(cls, names: Iterable[str], on_no_bone: NoBonePolicy = "error",
                   overrides: Mapping[str, Mapping[str, Any]] | None = None) -> Compose:
        overrides = overrides or {}
        return cls(tuple(make_transform(n, **dict(overrides.get(n, {}))) for n in names), on_no_bone)

    def draw(self, rng: np.random.Generator) -> tuple[Draw, ...]:
        draws = []
        for t in self.transforms:
            fires = bool(rng.random() < t.p)
            draws.append(Draw(t.name, fires, t.draw(rng)))
        return tuple(draws)

    def apply(self, image: Image, mask: Mask, draws: Sequence[Draw]) -> AugmentResult:
        check_image(image)
        check_mask(image, mask)
        result = AugmentResult(image, mask)
        for t, d in zip(self.transforms, draws, strict=True):
            if not d.applied:
                continue
            try:
                result.image, result.mask = t.apply(result.image, result.mask, d.params)
            except NoBoneError as exc:
                if self.on_no_bone == "error":
                    raise
                result.skipped.append((t.name, str(exc)))
                continue
            result.applied.append(t.name)
        return result

    def __call__(self, image: Image, mask: Mask, rng: np.random.Generator) -> AugmentResult:
        return self.apply(image, mask, self.draw(rng))
