"""Per-category pose networks, evaluated batched for a batch of mixed categories.

Every category has its own weights. A batch is laid out once, on the host, from its categories
(:class:`GroupLayout`): samples sorted by category and padded into a (U, M, F) block, U the
categories present and M the most samples of one category; each layer is then one batched
matrix product (``torch.baddbmm``) over the categories present, BatchNorm uses masked
per-category statistics, and the result is scattered back to the input order. Balanced
batches (the training sampler's) have no padding at all: their block is a reshape. There is no
Python loop over samples or categories, and nothing in the forward reads a value back from the
device.

Networks (widths scale with the feature size F of the backbone, ``scaled_widths``):
- regression: F-1000-500-d, BatchNorm + ReLU after each hidden layer, then ``pi * tanh``
  (axis-angle, d = 3) or L2 normalisation (quaternion, d = 4);
- classification: F-1000-500-K (logits; the softmax is in the loss);
- Bin & Delta: a Bin network F-1000-500-K and either one Delta network F-1000-500-d or, for
  the ``+`` models, K Delta networks F-100-d (one per bin; their first layers are one
  F-(K*100) layer per category, BatchNorm per feature is BatchNorm per bin).
"""

from __future__ import annotations

import math

import torch
from torch import nn


def scaled_widths(feature_dim: int, widths=(1000, 500), reference: int = 2048, minimum: int = 8) -> list[int]:
    """The paper's hidden widths (for a 2048-d ResNet-50 feature) scaled to ``feature_dim``."""
    return [max(minimum, int(round(w * feature_dim / reference))) for w in widths]


class GroupLayout:
    """Where each sample of a batch sits in the padded (U, M, ...) per-category block.

    Computed on the host from the batch's categories ``group`` (a CPU tensor or array; a tensor
    on a GPU is first copied to the host, which waits for it), then its index tensors are copied
    to ``device`` (default: ``group``'s) without blocking, from page-locked memory: built from
    the categories the caller holds on the host (the training loop, the monitor and the
    predictor do), a layout never waits for the GPU. A batch sorted by category with as many
    samples of each (the training sampler's balanced batches) is ``dense``: padding is a reshape.
    """

    def __init__(self, group, num_groups: int, device: torch.device | str | None = None):
        group = torch.as_tensor(group)
        device = group.device if device is None else torch.device(device)
        host = group.detach().to("cpu", torch.int64)
        self.n = n = host.shape[0]
        order = torch.argsort(host, stable=True)
        present, counts = torch.unique_consecutive(host[order], return_counts=True)
        self.all_present = len(present) == num_groups
        self.rows = rows = int(counts.max()) if n else 0
        starts = torch.cumsum(counts, 0) - counts
        slot = torch.repeat_interleave(torch.arange(len(present)), counts)
        pos = torch.arange(n) - starts[slot]
        mask = torch.zeros(len(present), rows, dtype=torch.bool)
        mask[slot, pos] = True
        self.dense = bool(torch.equal(order, torch.arange(n)) and bool((counts == rows).all()))
        self.order, self.present, self.counts, self.slot, self.pos, self.mask = (
            _host_to(t, device) for t in (order, present, counts, slot, pos, mask))

    def pad(self, x: torch.Tensor) -> torch.Tensor:
        """(N, ...) -> (U, M, ...), zeros in the padding."""
        if self.dense:
            return x.reshape((len(self.present), self.rows) + tuple(x.shape[1:]))
        out = x.new_zeros((len(self.present), self.rows) + tuple(x.shape[1:]))
        out[self.slot, self.pos] = x[self.order]
        return out

    def unpad(self, block: torch.Tensor) -> torch.Tensor:
        """(U, M, ...) -> (N, ...) in the original sample order."""
        if self.dense:
            return block.reshape((self.n,) + tuple(block.shape[2:]))
        out = block.new_empty((self.n,) + tuple(block.shape[2:]))
        out[self.order] = block[self.slot, self.pos]
        return out

    def select(self, param: torch.Tensor) -> torch.Tensor:
        """The rows of a per-group parameter (G, ...) for the groups present (no copy if all are)."""
        return param if self.all_present else param[self.present]


def _host_to(tensor: torch.Tensor, device: torch.device) -> torch.Tensor:
    """A host tensor on ``device``: to a GPU from page-locked memory, without blocking."""
    if device.type == "cpu":
        return tensor
    if device.type == "cuda":
        return tensor.pin_memory().to(device, non_blocking=True)
    return tensor.to(device)


class GroupedLinear(nn.Module):
    """One ``nn.Linear(in_features, out_features)`` per group, applied to a padded block."""

    def __init__(self, groups: int, in_features: int, out_features: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(groups, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(groups, out_features))
        # nn.Linear's initialisation, per group
        bound = 1.0 / math.sqrt(in_features)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, block: torch.Tensor, layout: GroupLayout) -> torch.Tensor:
        return torch.baddbmm(layout.select(self.bias)[:, None, :], block, layout.select(self.weight))


class GroupedBatchNorm1d(nn.Module):
    """``nn.BatchNorm1d(features)`` per group: statistics over the samples of each group only.

    Training: each group present is normalised by its batch mean and biased variance, and its
    running statistics are updated (momentum 0.1, unbiased variance); groups absent from the
    batch keep theirs. Evaluation: running statistics.
    """

    def __init__(self, groups: int, features: int, eps: float = 1e-5, momentum: float = 0.1):
        super().__init__()
        self.eps, self.momentum = eps, momentum
        self.weight = nn.Parameter(torch.ones(groups, features))
        self.bias = nn.Parameter(torch.zeros(groups, features))
        self.register_buffer("running_mean", torch.zeros(groups, features))
        self.register_buffer("running_var", torch.ones(groups, features))

    def forward(self, block: torch.Tensor, layout: GroupLayout) -> torch.Tensor:
        if self.training:
            mask = layout.mask[..., None].to(block.dtype)
            count = layout.counts.to(block.dtype)[:, None]
            mean = (block * mask).sum(1) / count
            centred = (block - mean[:, None, :]) * mask
            var = (centred * centred).sum(1) / count
            with torch.no_grad():
                unbiased = var * count / (count - 1).clamp(min=1)
                m = self.momentum
                if layout.all_present:
                    self.running_mean.mul_(1 - m).add_(m * mean)
                    self.running_var.mul_(1 - m).add_(m * unbiased)
                else:
                    idx = layout.present
                    self.running_mean[idx] = (1 - m) * self.running_mean[idx] + m * mean
                    self.running_var[idx] = (1 - m) * self.running_var[idx] + m * unbiased
        else:
            mean, var = layout.select(self.running_mean), layout.select(self.running_var)
        scale = layout.select(self.weight) / torch.sqrt(var + self.eps)
        return (block - mean[:, None, :]) * scale[:, None, :] + layout.select(self.bias)[:, None, :]


class GroupedMLP(nn.Module):
    """Per-group MLP ``dims[0] - ... - dims[-1]``: Linear, BatchNorm, ReLU between layers."""

    def __init__(self, groups: int, dims: list[int]):
        super().__init__()
        self.linears = nn.ModuleList(GroupedLinear(groups, a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.norms = nn.ModuleList(GroupedBatchNorm1d(groups, d) for d in dims[1:-1])

    def forward(self, block: torch.Tensor, layout: GroupLayout) -> torch.Tensor:
        for i, linear in enumerate(self.linears):
            block = linear(block, layout)
            if i < len(self.norms):
                block = torch.relu(self.norms[i](block, layout))
        return block


class PerBinDelta(nn.Module):
    """K Delta networks F-h-d per category: one F-(K*h) layer, BatchNorm, ReLU, then K h-d layers."""

    def __init__(self, groups: int, bins: int, feature_dim: int, hidden: int, out_dim: int):
        super().__init__()
        self.bins, self.hidden, self.out_dim = bins, hidden, out_dim
        self.first = GroupedLinear(groups, feature_dim, bins * hidden)
        self.norm = GroupedBatchNorm1d(groups, bins * hidden)
        bound = 1.0 / math.sqrt(hidden)
        self.weight = nn.Parameter(torch.empty(groups, bins, hidden, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(groups, bins, out_dim).uniform_(-bound, bound))

    def forward(self, block: torch.Tensor, layout: GroupLayout) -> torch.Tensor:
        u, m = block.shape[:2]
        h = torch.relu(self.norm(self.first(block, layout), layout)).view(u, m, self.bins, self.hidden)
        out = torch.einsum("umkh,ukho->umko", h, layout.select(self.weight))
        return out + layout.select(self.bias)[:, None]  # (U, M, K, d)


class PoseHead(nn.Module):
    """All per-category pose networks of one model; ``forward(features, category) -> dict``.

    Output keys: ``pose`` (N, d) for regression; ``logits`` (N, K) for classification and
    Bin & Delta; ``delta`` (N, d) or (N, K, d) for Bin & Delta.
    """

    def __init__(self, family: str, repr: str, categories: int, feature_dim: int, k: int = 0,
                 per_bin: bool = False, widths: list[int] | None = None, bin_delta_width: int | None = None):
        super().__init__()
        from posepipe.models.losses import POSE_DIM

        self.family, self.repr, self.categories = family, repr, categories
        d = POSE_DIM[repr]
        widths = list(widths or scaled_widths(feature_dim))
        self.bin_net = self.delta_net = self.pose_net = None
        if family == "regression":
            self.pose_net = GroupedMLP(categories, [feature_dim, *widths, d])
        elif family == "classification":
            self.bin_net = GroupedMLP(categories, [feature_dim, *widths, k])
        else:
            self.bin_net = GroupedMLP(categories, [feature_dim, *widths, k])
            if per_bin:
                hidden = bin_delta_width or scaled_widths(feature_dim, (100,))[0]
                self.delta_net = PerBinDelta(categories, k, feature_dim, hidden, d)
            else:
                self.delta_net = GroupedMLP(categories, [feature_dim, *widths, d])

    def forward(self, features: torch.Tensor, category: torch.Tensor, layout: GroupLayout | None = None) -> dict:
        """``layout``: the batch's :class:`GroupLayout` (made from ``category`` when not given)."""
        if layout is None:
            layout = GroupLayout(category, self.categories, features.device)
        block = layout.pad(features)
        out = {}
        if self.pose_net is not None:
            pose = layout.unpad(self.pose_net(block, layout))
            if self.repr == "axis-angle":
                pose = math.pi * torch.tanh(pose)
            else:
                pose = pose / pose.norm(dim=-1, keepdim=True).clamp(min=1e-12)
            out["pose"] = pose
        if self.bin_net is not None:
            out["logits"] = layout.unpad(self.bin_net(block, layout))
        if self.delta_net is not None:
            out["delta"] = layout.unpad(self.delta_net(block, layout))
        return out
