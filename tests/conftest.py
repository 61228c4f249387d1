"""Shared fixtures: the repo's own small real files, and ../shared/data when it is present."""

from __future__ import annotations

import signal
from pathlib import Path

import laspy
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "data"
SAMPLE = REPO / "data" / "test_data_77055_627760_LA93_IGN69.laz"
SHARED = REPO.parent / "shared" / "data"
NO_SHARED = "../shared/data is absent (it sits beside the checkout on the dev machines and in CI)"


def shared(rel: str) -> Path:
    """A path in ../shared/data, skipping the test (with the reason) when the data is absent."""
    path = SHARED / rel
    if not path.exists():
        pytest.skip(f"{NO_SHARED}: needs {rel}")
    return path


def mutated_checkpoint(src: Path, path: Path, mutate) -> Path:
    """``src``'s contents, changed in place by ``mutate(state)``, saved at ``path`` (a hostile checkpoint)."""
    import torch

    state = torch.load(src, weights_only=True)
    mutate(state)
    torch.save(state, path)
    return path


def shared_files(pattern: str) -> list[Path]:
    """Files under ../shared/data matching ``pattern`` (empty if the data is absent)."""
    return sorted(SHARED.glob(pattern)) if SHARED.exists() else []


@pytest.fixture
def sample() -> Path:
    return SAMPLE


@pytest.fixture
def fixtures() -> Path:
    return FIXTURES


def read_xyz(path: Path) -> np.ndarray:
    las = laspy.read(path)
    return np.stack([las.x, las.y, las.z], axis=1)


@pytest.fixture(scope="session")
def tiny_weights(tmp_path_factory):
    """A small random-initialised FG-Net checkpoint: engine tests must not depend on trained quality."""
    import torch

    from fgcloud.classes import DEFAULT_CLASS_MAP
    from fgcloud.models.fgnet import FGNet, FGNetConfig
    from fgcloud.models.weights import save_checkpoint

    torch.manual_seed(0)
    model = FGNet(FGNetConfig(dims=(8, 16, 16, 32, 32), stem=8, k=8, kernel_points=5, num_classes=5)).eval()
    path = tmp_path_factory.mktemp("weights") / "tiny.pt"
    save_checkpoint(path, model, DEFAULT_CLASS_MAP, {"note": "random init for tests"})
    return path


@pytest.fixture(scope="session")
def shipped_exports(tmp_path_factory) -> dict:
    """The shipped weights exported once per test session: {"onnx": path, "torchscript": path} (about 20 s)."""
    pytest.importorskip("onnxruntime", reason="onnxruntime is the [onnx] extra")
    from fgcloud.inference.backends import export_model
    from fgcloud.models.pretrained import resolve_weights

    folder = tmp_path_factory.mktemp("export")
    return {fmt: Path(export_model(resolve_weights(None), fmt, str(folder / f"fgnet.{ext}"))["file"])
            for fmt, ext in (("onnx", "onnx"), ("torchscript", "ts"))}


def pytest_configure(config) -> None:
    """The commands these tests start must take a hangup as a terminal's (several send them SIGHUP): under
    ``nohup pytest`` they would inherit an ignored SIGHUP and keep it, as ``nohup fgcloud`` does
    (``fgcloud.signals.install_signal_handlers``)."""
    if signal.getsignal(signal.SIGHUP) == signal.SIG_IGN:
        signal.signal(signal.SIGHUP, signal.SIG_DFL)
