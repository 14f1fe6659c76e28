"""A training-side wrapper: augment a map-style dataset reproducibly, whatever the DataLoader does.

Each item's generator is seeded from (seed, epoch, index) alone, so the augmented sample does not
depend on which worker loaded it, in which order, or how many workers there are; ``set_epoch`` gives
every epoch new draws. It is a plain ``__len__``/``__getitem__`` class, so a torch DataLoader takes it
as it is; ``to_tensor=True`` returns float tensors (1, H, W), the image scaled to [0, 1].
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from operators.augment.base import Compose


class AugmentedDataset:
    def __init__(self, base: Sequence[Any], compose: Compose, seed: int, *, to_tensor: bool = False) -> None:
        self.base = base
        self.compose = compose
        self.seed = int(seed)
        self.epoch = 0
        self.to_tensor = to_tensor

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.base)

    def rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, int(index)]))

    def __getitem__(self, index: int) -> tuple[Any, ...]:
        """(image, mask, *the rest of the base item unchanged)."""
        image, mask, *rest = self.base[index]
        result = self.compose(image, mask, self.rng(index))
        if not self.to_tensor:
            return (result.image, result.mask, *rest)
        import torch

        scale = 255.0 if result.image.dtype == np.uint8 else 1.0
        img = torch.from_numpy(np.ascontiguousarray(result.image, np.float32) / np.float32(scale))[None]
        msk = None if result.mask is None else torch.from_numpy((result.mask > 0).astype(np.float32))[None]
        return (img, msk, *rest)
