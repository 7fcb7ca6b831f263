"""robot/learn/common.py: the helpers the trainers share (numpy only, no PyTorch)."""

from __future__ import annotations

import numpy as np


def test_channel_mean_std_matches_numpy_on_the_whole_set() -> None:
    from robot.learn.common import channel_mean_std

    images = np.random.default_rng(3).integers(0, 256, (37, 9, 7, 3), dtype=np.uint8)
    mean, std = channel_mean_std(images, chunk=5)  # several chunks, the last one short
    x = images.astype(np.float64) / 255.0
    np.testing.assert_allclose(mean, x.mean(axis=(0, 1, 2)), rtol=1e-10)
    np.testing.assert_allclose(std, x.std(axis=(0, 1, 2), ddof=1), rtol=1e-9)


def test_a_constant_channel_gets_the_floor_not_a_zero_deviation() -> None:
    from robot.learn.common import channel_mean_std

    images = np.full((4, 3, 3, 3), 128, np.uint8)
    images[..., 0] = np.arange(4, dtype=np.uint8)[:, None, None] * 60
    mean, std = channel_mean_std(images)
    np.testing.assert_allclose(mean[1:], 128 / 255)
    assert std[0] > 0.1 and std[1] == std[2] == 1e-3


def _small_net():  # a conv + batch norm + ReLU, a plain conv with bias, a linear layer
    import torch
    from torch import nn

    torch.manual_seed(0)
    net = nn.Sequential(
        nn.Sequential(nn.Conv2d(3, 8, 3, padding=1, bias=False), nn.BatchNorm2d(8), nn.ReLU()),
        nn.Conv2d(8, 4, 1), nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(4, 2),
    )
    with torch.no_grad():  # a norm that is not the identity, as after training
        net[0][1].running_mean.uniform_(-1, 1)
        net[0][1].running_var.uniform_(0.5, 2)
        net[0][1].weight.uniform_(0.5, 1.5)
        net[0][1].bias.uniform_(-1, 1)
    return net.eval()


def test_an_exported_model_loads_back_into_its_architecture_and_exports_the_same(tmp_path) -> None:
    import onnxruntime as ort
    import torch

    from robot.learn.common import export_onnx, load_onnx_weights

    net, x = _small_net(), torch.rand(2, 3, 12, 16)
    export_onnx(net, (x,), tmp_path / "a.onnx", input_names=["image"], output_names=["out"])
    again = _small_net()
    for p in again.parameters():
        torch.nn.init.zeros_(p)
    load_onnx_weights(again, tmp_path / "a.onnx")  # the norm was folded into the convolution
    assert not again.training
    np.testing.assert_allclose(again(x).detach().numpy(), net(x).detach().numpy(), atol=1e-5)
    export_onnx(again, (x,), tmp_path / "b.onnx", input_names=["image"], output_names=["out"], reference=net)
    a, b = (ort.InferenceSession(str(tmp_path / n), providers=["CPUExecutionProvider"]) for n in ("a.onnx", "b.onnx"))
    np.testing.assert_allclose(a.run(None, {"image": x.numpy()})[0], b.run(None, {"image": x.numpy()})[0], atol=1e-5)


def test_weights_of_another_architecture_are_refused_naming_the_file_and_tensor(tmp_path) -> None:
    import pytest
    import torch
    from torch import nn

    from robot.errors import UsageError
    from robot.learn.common import export_onnx, load_onnx_weights

    export_onnx(_small_net(), (torch.rand(1, 3, 8, 8),), tmp_path / "a.onnx", input_names=["image"], output_names=["out"])
    wider = nn.Sequential(nn.Sequential(nn.Conv2d(3, 16, 3, padding=1, bias=False), nn.BatchNorm2d(16), nn.ReLU()))
    with pytest.raises(UsageError, match=r"a\.onnx: initializer '0\.0\.weight' has shape \[8, 3, 3, 3\]; the network expects \[16, 3, 3, 3\]"):
        load_onnx_weights(wider, tmp_path / "a.onnx")
    other = nn.Sequential(nn.Linear(5, 5))
    with pytest.raises(UsageError, match=r"a\.onnx: no weights for 2 of the network's parameters"):
        load_onnx_weights(other, tmp_path / "a.onnx")


def test_the_parity_check_compares_against_the_reference_module(tmp_path) -> None:
    import pytest
    import torch

    from robot.errors import UsageError
    from robot.learn.common import export_onnx

    net, other = _small_net(), _small_net()
    with torch.no_grad():
        other[-1].bias.add_(1.0)  # a rewrite that changed the function
    with pytest.raises(UsageError, match="differ from PyTorch's by more than 0.0001"):
        export_onnx(other, (torch.rand(1, 3, 8, 8),), tmp_path / "c.onnx", input_names=["image"], output_names=["out"],
                    reference=net)


def test_a_file_that_is_not_onnx_is_refused_by_name(tmp_path) -> None:
    import pytest

    from robot.errors import UsageError
    from robot.learn.common import load_onnx_weights

    (tmp_path / "bad.onnx").write_bytes(b"\x00\xffnot a protobuf")
    for path in (tmp_path / "bad.onnx", tmp_path / "missing.onnx"):
        with pytest.raises(UsageError, match=f"{path.name}: cannot read the ONNX model"):
            load_onnx_weights(_small_net(), path)
