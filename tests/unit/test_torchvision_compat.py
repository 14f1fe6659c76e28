"""torchvision's model definitions work beside the CPU build of torch."""

import pytest
import torch

from operators.torchvision_compat import import_torchvision


@pytest.mark.parametrize("name", ["resnet18", "densenet121", "vgg11_bn"])
def test_the_seed_architectures_build_and_run_on_the_cpu(name: str) -> None:
    tv = import_torchvision()
    model = getattr(tv.models, name)(weights=None, num_classes=2).eval()
    with torch.no_grad():
        logits = model(torch.zeros(2, 3, 64, 64))
    assert logits.shape == (2, 2)
    assert torch.isfinite(logits).all()


def test_a_compiled_op_fails_loudly_instead_of_silently() -> None:
    tv = import_torchvision()
    with pytest.raises((NotImplementedError, RuntimeError)):
        tv.ops.nms(torch.zeros(1, 4), torch.zeros(1), 0.5)
