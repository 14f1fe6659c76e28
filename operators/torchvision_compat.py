"""Import torchvision beside the CPU build of torch.

PyPI's torchvision 0.28.0 is built against the CUDA torch: its compiled ops (``torchvision::nms``,
``roi_align``, ...) fail to load beside ``torch==2.13.0+cpu``, and its import then stops when it
registers fake kernels for those ops ("operator torchvision::nms does not exist"). We use only the
pure-Python parts (model definitions, transforms), so when the compiled ops are missing we declare
their names with a placeholder schema before the import; calling one of them raises at once.
"""

from __future__ import annotations

from types import ModuleType

import torch

_COMPILED_OPS = (
    "nms", "qnms", "roi_align", "_roi_align_backward", "ps_roi_align", "_ps_roi_align_backward",
    "roi_pool", "_roi_pool_backward", "ps_roi_pool", "_ps_roi_pool_backward", "qroi_align",
    "deform_conv2d", "_deform_conv2d_backward",
)
_placeholders: torch.library.Library | None = None


def _compiled_ops_loaded() -> bool:
    try:
        torch.ops.torchvision.nms  # noqa: B018 - resolving the op is the check
    except (AttributeError, RuntimeError):
        return False
    return True


def import_torchvision() -> ModuleType:
    """``torchvision``, imported so that its models and transforms work on the CPU build of torch."""
    global _placeholders
    if _placeholders is None and not _compiled_ops_loaded():
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torchvision's own "failed to load image extension"
            _placeholders = torch.library.Library("torchvision", "DEF")
            for name in _COMPILED_OPS:
                _placeholders.define(f"{name}(Tensor input) -> Tensor")
            import torchvision
    import torchvision

    return torchvision
