"""A small random-initialised FG-Net checkpoint: engine tests must not depend on trained quality."""

from __future__ import annotations

import pytest
import torch

from fgcloud.inference.predict import DEFAULT_CLASS_MAP
from fgcloud.models.fgnet import FGNet, FGNetConfig
from fgcloud.models.weights import save_checkpoint

TINY = FGNetConfig(dims=(8, 16, 16, 32, 32), stem=8, k=8, kernel_points=5, num_classes=5)


@pytest.fixture(scope="session")
def tiny_weights(tmp_path_factory):
    torch.manual_seed(0)
    model = FGNet(TINY).eval()
    path = tmp_path_factory.mktemp("weights") / "tiny.pt"
    save_checkpoint(path, model, DEFAULT_CLASS_MAP, {"note": "random init for tests"})
    return path
