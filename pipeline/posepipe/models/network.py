"""A whole model of the paper: feature network, per-category pose networks, key poses.

``PoseNetwork(config)`` is built from a JSON-able config (:func:`posepipe.training.run.network_config`,
stored in ``model.pt`` so a run can be loaded without its settings); ``forward(images, category)``
takes float images already normalised (N, 3, S, S) and category indices (N,), and returns the
head's dict.
``normalise`` turns uint8 RGB (N, S, S, 3) at the network's size into that input
(:func:`posepipe.io.images.resize_images` resizes).

Convention: ``centers`` buffer (C, K, d): the key poses z_k of each category, axis-angle or
    quaternion order (posepipe.geometry), in the run's target convention; zeros (C, 0, d)
    for regression models.
"""

from __future__ import annotations

import torch
from torch import nn

from posepipe.models.backbones import build_backbone
from posepipe.models.heads import GroupLayout, PoseHead
from posepipe.models.losses import POSE_DIM


class PoseNetwork(nn.Module):
    def __init__(self, config: dict, pretrained: str = "", weights: str = "", freeze: bool = False):
        super().__init__()
        self.config = dict(config)
        self.backbone, self.spec = build_backbone(config["backbone"], pretrained=pretrained, weights=weights,
                                                  freeze=freeze, image_size=config["image_size"],
                                                  width=config.get("width", 0))  # models saved before the key: 0
        self.frozen = freeze
        self.config["image_size"] = self.spec.image_size
        statistics = config.get("batch_statistics", "category")  # models saved before the key: "category"
        self.head = PoseHead(config["family"], config["repr"], len(config["classes"]), self.spec.feature_dim,
                             k=config["k"], per_bin=config["per_bin"], widths=config["head_widths"] or None,
                             bin_delta_width=config["bin_delta_width"] or None,
                             batch_statistics="category" if statistics == "category" else "batch")
        d = POSE_DIM[config["repr"]]
        self.register_buffer("centers", torch.zeros(len(config["classes"]), config["k"], d, dtype=torch.float32))
        self.register_buffer("mean", torch.tensor(self.spec.mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(self.spec.std, dtype=torch.float32).view(1, 3, 1, 1))

    @property
    def image_size(self) -> int:
        return self.spec.image_size

    def compile_features(self) -> None:
        """Train through ``torch.compile`` of the feature network (its forward and backward): the
        training forwards only, whose batch shape is fixed; evaluation stays eager (its last batch
        is smaller, which would compile again). The compiled callable is kept outside the module's
        children, so the state dict and its keys do not change."""
        self.__dict__["_compiled_backbone"] = torch.compile(self.backbone, dynamic=False)

    def features(self, images: torch.Tensor) -> torch.Tensor:
        compiled = self.__dict__.get("_compiled_backbone")
        return compiled(images) if compiled is not None and self.training else self.backbone(images)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen:
            self.backbone.eval()  # frozen features: BatchNorm statistics stay the pretrained ones
        return self

    def normalise(self, images_uint8_nhwc: torch.Tensor) -> torch.Tensor:
        """uint8 (N, S, S, 3) at the network's size -> normalised float (N, 3, S, S)."""
        return self.standardise(self.unit_float(images_uint8_nhwc))

    def unit_float(self, images_uint8_nhwc: torch.Tensor) -> torch.Tensor:
        """uint8 (N, S, S, 3) -> float RGB in [0, 1], (N, 3, S, S) (what augmentation works on)."""
        return images_uint8_nhwc.permute(0, 3, 1, 2).to(self.mean.dtype) / 255.0

    def standardise(self, images_unit: torch.Tensor) -> torch.Tensor:
        """Float RGB in [0, 1], (N, 3, S, S) -> the network's input (mean / std per channel)."""
        return (images_unit - self.mean) / self.std

    def forward(self, images: torch.Tensor, category: torch.Tensor, layout: GroupLayout | None = None,
                passes: list[torch.Tensor] | None = None) -> dict:
        """The head's dict for ``images`` (N, 3, S, S) of ``category`` (N,). ``layout``: the
        per-category layout of the batch (:class:`~posepipe.models.heads.GroupLayout` of
        ``category``, built on the host so the forward never waits for the GPU); made from
        ``category`` when not given. ``passes``: index tensors that split the batch into forward
        passes of their own (feature network and pose networks, each with its own BatchNorm
        statistics in training), as the released code forwards the real and the rendered half of a
        batch; None or one: a single pass (each pass builds its own layout, from device tensors)."""
        if not passes or len(passes) == 1:
            return self.head(self.features(images), category, layout)
        parts = [self.head(self.features(images[rows]), category[rows]) for rows in passes]
        order = torch.cat(passes)
        inverse = torch.empty_like(order)
        inverse[order] = torch.arange(len(order), device=order.device)
        return {key: torch.cat([part[key] for part in parts])[inverse] for key in parts[0]}
