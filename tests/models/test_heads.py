"""Per-category heads: batched heads against a per-category oracle, BatchNorm statistics, Bin & Delta widths."""

import numpy as np
import pytest
import torch
from torch import nn

from posepipe.models.heads import GroupedMLP, GroupLayout, PerBinDelta, PoseHead, scaled_widths

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def oracle_mlp(mlp: GroupedMLP, group: int) -> nn.Sequential:
    """Plain Linear / BatchNorm1d / ReLU layers holding group ``group``'s weights."""
    layers = []
    for i, lin in enumerate(mlp.linears):
        a, b = lin.weight.shape[1:]
        linear = nn.Linear(a, b).double()
        linear.weight.data = lin.weight.data[group].T.clone()
        linear.bias.data = lin.bias.data[group].clone()
        layers.append(linear)
        if i < len(mlp.norms):
            n = mlp.norms[i]
            bn = nn.BatchNorm1d(b).double()
            bn.weight.data = n.weight.data[group].clone()
            bn.bias.data = n.bias.data[group].clone()
            bn.running_mean.data = n.running_mean.data[group].clone()
            bn.running_var.data = n.running_var.data[group].clone()
            layers += [bn, nn.ReLU()]
    return nn.Sequential(*layers)


def perturb(module):
    with torch.no_grad():
        for name, b in module.named_buffers():
            if "running" in name:
                b.uniform_(0.5, 1.5)
        for p in module.parameters():
            p.add_(0.1 * torch.randn_like(p))


@pytest.mark.parametrize("training", [True, False])
@pytest.mark.parametrize("groups_present", ["all", "some"])
def test_grouped_mlp_equals_per_category_networks(training, groups_present):
    torch.manual_seed(0)
    mlp = GroupedMLP(4, [6, 5, 4, 3]).double()
    perturb(mlp)
    category = torch.tensor([2, 0, 2, 3, 1, 0, 2, 3, 1] if groups_present == "all" else [2, 0, 2, 0, 2])
    x = torch.randn(len(category), 6, dtype=torch.float64)
    oracles = {g: oracle_mlp(mlp, g).train(training) for g in range(4)}
    mlp.train(training)
    layout = GroupLayout(category, 4)
    got = layout.unpad(mlp(layout.pad(x), layout))
    for g in category.unique().tolist():
        rows = category == g
        torch.testing.assert_close(got[rows], oracles[g](x[rows]))


@pytest.mark.parametrize("groups_present", ["all", "some"])
def test_grouped_batchnorm_running_statistics_from_the_inputs(groups_present):
    """Oracle in NumPy from the inputs: per category present, the first layer's outputs, their
    mean and unbiased variance, ``0.9 * old + 0.1 * batch`` (BatchNorm1d's momentum 0.1, the
    old values read before the forward); absent categories keep theirs."""
    torch.manual_seed(0)
    mlp = GroupedMLP(4, [6, 5, 4, 3]).double().train()
    perturb(mlp)
    category = torch.tensor([2, 0, 2, 3, 1, 0, 2, 3, 1] if groups_present == "all" else [2, 0, 2, 0, 2])
    x = torch.randn(len(category), 6, dtype=torch.float64)
    old_mean = mlp.norms[0].running_mean.numpy().copy()
    old_var = mlp.norms[0].running_var.numpy().copy()
    weight, bias = mlp.linears[0].weight.detach().numpy(), mlp.linears[0].bias.detach().numpy()
    layout = GroupLayout(category, 4)
    mlp(layout.pad(x), layout)
    xs, cs = x.numpy(), category.numpy()
    for g in range(4):
        rows = xs[cs == g]
        if len(rows) == 0:
            want_mean, want_var = old_mean[g], old_var[g]
        else:
            h = rows @ weight[g] + bias[g]
            want_mean = 0.9 * old_mean[g] + 0.1 * h.mean(0)
            want_var = 0.9 * old_var[g] + 0.1 * h.var(0, ddof=1)
        np.testing.assert_allclose(mlp.norms[0].running_mean[g].numpy(), want_mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(mlp.norms[0].running_var[g].numpy(), want_var, rtol=1e-12, atol=1e-12)
    if groups_present == "some":
        assert 1 not in cs and 3 not in cs


def test_per_bin_delta_equals_one_network_per_bin():
    torch.manual_seed(1)
    net = PerBinDelta(groups=3, bins=4, feature_dim=6, hidden=5, out_dim=3).double().eval()
    perturb(net)
    category = torch.tensor([1, 0, 1, 2, 2])
    x = torch.randn(5, 6, dtype=torch.float64)
    layout = GroupLayout(category, 3)
    got = layout.unpad(net(layout.pad(x), layout))  # (N, K, d)
    for i, c in enumerate(category.tolist()):
        for k in range(4):
            sl = slice(k * 5, (k + 1) * 5)
            h = x[i] @ net.first.weight[c][:, sl] + net.first.bias[c][sl]
            h = (h - net.norm.running_mean[c][sl]) / torch.sqrt(net.norm.running_var[c][sl] + 1e-5)
            h = torch.relu(h * net.norm.weight[c][sl] + net.norm.bias[c][sl])
            torch.testing.assert_close(got[i, k], h @ net.weight[c, k] + net.bias[c, k])


def test_pose_head_outputs():
    torch.manual_seed(2)
    category = torch.tensor([0, 1, 1, 0])
    x = torch.randn(4, 16)
    head = PoseHead("regression", "axis-angle", 2, 16, widths=[8, 8])
    pose = head(x, category)["pose"]
    assert pose.shape == (4, 3) and (pose.abs() <= torch.pi).all()
    q = PoseHead("regression", "quaternion", 2, 16, widths=[8, 8])(x, category)["pose"]
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(4))
    out = PoseHead("bin-delta", "axis-angle", 2, 16, k=5, per_bin=True, widths=[8, 8], bin_delta_width=4)(x, category)
    assert out["logits"].shape == (4, 5) and out["delta"].shape == (4, 5, 3)
    out = PoseHead("bin-delta", "quaternion", 2, 16, k=5, widths=[8, 8])(x, category)
    assert out["delta"].shape == (4, 4)


def test_widths_scale_with_feature_size():
    assert scaled_widths(2048) == [1000, 500]
    assert scaled_widths(512) == [250, 125]
    assert scaled_widths(2048, (100,)) == [100]
    head = PoseHead("bin-delta", "axis-angle", 2, 2048, k=16, per_bin=True)
    assert head.bin_net.linears[0].weight.shape == (2, 2048, 1000)
    assert head.bin_net.linears[2].weight.shape == (2, 500, 16)
    assert head.delta_net.first.weight.shape == (2, 2048, 16 * 100)


def test_a_layout_from_host_categories_reads_no_device_tensor():
    """The training loop's case: categories on the host give the layout; the features and the
    device copy of the categories are only computed on (``DeviceTensor`` raises on any read to
    the host). Building the layout from the device categories themselves reads them, which the
    trap catches (the check that it would see a read)."""
    from helpers.device_reads import DeviceRead, on_device

    torch.manual_seed(3)
    host = torch.tensor([0, 0, 1, 1, 2, 2])
    head = PoseHead("bin-delta", "axis-angle", 3, 16, k=5, per_bin=True, widths=[8, 8], bin_delta_width=4).train()
    features, category = on_device(torch.randn(6, 16)), on_device(host.clone())
    layout = GroupLayout(host, 3)
    assert layout.dense
    out = head(features, category, layout)
    loss = out["logits"].sum() + out["delta"].sum()
    loss.backward()
    uneven = GroupLayout(torch.tensor([2, 0, 2, 0, 2]), 3)
    assert not uneven.dense and not uneven.all_present
    head(on_device(torch.randn(5, 16)), on_device(torch.tensor([2, 0, 2, 0, 2])), uneven)
    with pytest.raises(DeviceRead):
        head(features, category)


@pytest.mark.parametrize("category", [[0, 0, 1, 1, 2, 2], [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3], [2, 0, 2, 3, 1, 0]])
def test_dense_and_padded_layouts_give_the_same_outputs_and_gradients(category):
    """A balanced sorted batch is laid out by reshapes (``dense``); the padded scatter / gather
    it replaces gives the same outputs and gradients, bit for bit."""
    torch.manual_seed(4)
    head = PoseHead("bin-delta", "axis-angle", 4, 12, k=3, per_bin=True, widths=[6, 5], bin_delta_width=4).train()
    perturb(head)
    group = torch.tensor(category)
    x = torch.randn(len(group), 12)
    results = []
    for dense in (True, False):
        layout = GroupLayout(group, 4)
        layout.dense = dense and layout.dense
        features = x.clone().requires_grad_(True)
        head.zero_grad()
        out = head(features, group, layout)
        (out["logits"].square().sum() + out["delta"].sum()).backward()
        results.append([out["logits"], out["delta"], features.grad] + [p.grad for p in head.parameters()])
    for a, b in zip(*results):
        assert torch.equal(a, b)
