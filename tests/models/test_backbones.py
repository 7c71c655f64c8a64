"""Backbones: feature sizes, the small and ResNet variants, and --weights files."""

import pytest
import torch
from torch import nn

from posepipe.core.errors import InputError
from posepipe.models.backbones import build_backbone

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def test_small_backbone_and_resnet50_feature_sizes():
    net, spec = build_backbone("small")
    assert spec.feature_dim == 128 and spec.image_size == 64
    assert net(torch.zeros(2, 3, 32, 32)).shape == (2, 128)
    net, spec = build_backbone("resnet50")  # no forward pass: slow on 2 cores
    assert spec.feature_dim == 2048 and spec.image_size == 224
    assert isinstance(net.fc, nn.Identity) and net.layer4[-1].conv3.out_channels == 2048


def test_a_width_sets_the_small_networks_channels():
    flat, spec = build_backbone("small_flat", image_size=48, width=24)
    convs = [m for m in flat if isinstance(m, nn.Conv2d)]
    assert [c.out_channels for c in convs] == [24, 48, 96, 96]
    assert [m.num_groups for m in flat if isinstance(m, nn.GroupNorm)] == [8] * 4
    assert flat[-2].in_features == 96 * 3 * 3 and spec.feature_dim == 512  # 48 px: a 3 x 3 map flattened
    assert flat(torch.zeros(2, 3, 48, 48)).shape == (2, 512)
    small, spec = build_backbone("small", width=16)
    assert spec.feature_dim == 64 and small(torch.zeros(2, 3, 32, 32)).shape == (2, 64)
    default, _ = build_backbone("small_flat", image_size=48)  # 0: the network's own width, 32
    assert [m.out_channels for m in default if isinstance(m, nn.Conv2d)] == [32, 64, 128, 128]


@pytest.mark.parametrize("name, width, message", [
    ("resnet18", 16, "a setting of the small and small_flat networks, not of resnet18"),
    ("small_flat", 12, "a multiple of 8"),
    ("small", -8, "a whole number of channels"),
    ("small", True, "a whole number of channels"),
])
def test_a_width_that_does_not_fit_is_an_input_error(name, width, message):
    with pytest.raises(InputError, match=message):
        build_backbone(name, image_size=48, width=width)


def test_weights_file_loads_a_saved_state_dict(tmp_path):
    import torchvision

    torch.manual_seed(3)
    full = torchvision.models.resnet18()  # a full model: its fc.* keys are dropped on loading
    path = tmp_path / "resnet18.pth"
    torch.save(full.state_dict(), path)
    net, spec = build_backbone("resnet18", weights=path)
    assert spec.feature_dim == 512
    for name, value in net.state_dict().items():
        assert torch.equal(value, full.state_dict()[name]), name
    frozen, _ = build_backbone("resnet18", weights=path, freeze=True)
    assert not any(p.requires_grad for p in frozen.parameters())


def test_bad_weights_and_unknown_pretrained_name_are_input_errors(tmp_path):
    small, _ = build_backbone("small")
    path = tmp_path / "small.pt"
    torch.save(small.state_dict(), path)
    with pytest.raises(InputError, match="does not fit the resnet18"):
        build_backbone("resnet18", weights=path)
    (tmp_path / "junk.pt").write_bytes(b"not a state dict")
    with pytest.raises(InputError, match="junk.pt"):
        build_backbone("small", weights=tmp_path / "junk.pt")
    with pytest.raises(InputError, match="not found"):
        build_backbone("small", weights=tmp_path / "missing.pt")
    with pytest.raises(InputError, match="unknown torchvision weights"):
        build_backbone("resnet50", pretrained="NO_SUCH_WEIGHTS")
    with pytest.raises(InputError, match="unknown backbone"):
        build_backbone("resnet7")


@pytest.mark.parametrize("size", [32, 48, 64])
def test_small_flat_flattens_the_last_feature_map(size):
    net, spec = build_backbone("small_flat", image_size=size)
    assert spec.feature_dim == 512 and spec.image_size == size
    linear = [m for m in net.modules() if isinstance(m, nn.Linear)]
    assert len(linear) == 1 and linear[0].in_features == 128 * (size // 16) ** 2
    assert not any(isinstance(m, nn.AdaptiveAvgPool2d) for m in net.modules())
    torch.manual_seed(0)
    x = torch.randn(2, 3, size, size)
    assert net(x).shape == (2, 512)
    # a feature depends on where a part is: moving the content changes it (a global average would
    # keep a circularly shifted map's mean nearly the same; the flattened map does not)
    shifted = torch.roll(x, shifts=size // 2, dims=3)
    assert not torch.allclose(net(x), net(shifted), atol=1e-3)


def test_resnet18_s2_has_a_3x3_stride_2_stem_and_no_maxpool():
    net, spec = build_backbone("resnet18_s2")
    assert spec.feature_dim == 512 and spec.image_size == 64
    assert net.conv1.kernel_size == (3, 3) and net.conv1.stride == (2, 2)
    assert isinstance(net.maxpool, nn.Identity)
    stem = net.relu(net.bn1(net.conv1(torch.zeros(1, 3, 64, 64))))
    assert stem.shape[-2:] == (32, 32)  # the ImageNet stem (7x7 s2 + max-pool) would give 16 x 16
    assert net(torch.randn(2, 3, 64, 64)).shape == (2, 512)
    with pytest.raises(InputError, match="no torchvision weights"):
        build_backbone("resnet18_s2", pretrained="DEFAULT")


def test_small_cnn_pools_before_relu_bit_for_bit_as_relu_then_pool():
    """The blocks' pool-then-ReLU order gives the outputs and gradients of conv - GroupNorm - ReLU -
    pool exactly (max and ReLU commute; a tie of negatives has zero gradient either way)."""
    import copy

    import torch

    from posepipe.models.backbones import small_cnn

    torch.manual_seed(0)
    ours = small_cnn(8)
    assert [type(m) for m in ours][:4] == [torch.nn.Conv2d, torch.nn.GroupNorm, torch.nn.MaxPool2d, torch.nn.ReLU]
    layers = list(copy.deepcopy(ours))
    for i in range(len(layers) - 1):  # the reference order: ReLU, then MaxPool2d
        if isinstance(layers[i], torch.nn.MaxPool2d) and isinstance(layers[i + 1], torch.nn.ReLU):
            layers[i], layers[i + 1] = layers[i + 1], layers[i]
    reference = torch.nn.Sequential(*layers)
    assert [type(m) for m in reference][:4] == [torch.nn.Conv2d, torch.nn.GroupNorm, torch.nn.ReLU,
                                                torch.nn.MaxPool2d]
    x = torch.randn(6, 3, 32, 32)
    out_ours, out_reference = ours(x), reference(x)
    assert torch.equal(out_ours, out_reference)
    out_ours.square().sum().backward()
    out_reference.square().sum().backward()
    for a, b in zip(ours.parameters(), reference.parameters()):
        assert torch.equal(a.grad, b.grad)
