"""2D image augmentation of training batches: shifts and colour jitter.

Drawing the parameters (:func:`sample_augmentation`) is kept apart from applying them
(:func:`apply_augmentation`), so that a test or a figure can apply known parameters and a run's
draws depend only on its seeds. The train stage's ``[augment]`` manifest table
(:class:`posepipe.training.config.AugmentConfig`) sets the ranges; all zero (the default) leaves
every image as it is and draws nothing.

Convention: images are float RGB in [0, 1], (N, 3, S, S), before the network's mean / std
    normalisation.
Convention: a shift (dx, dy) is in integer pixels of the network's input; +dx moves the
    content right, +dy down: ``out[y, x] = in[clamp(y - dy), clamp(x - dx)]``, the edge pixels
    replicated (OpenCV's ``BORDER_REPLICATE``). dx and dy are drawn uniformly from the integers
    ``-shift .. shift``.
Convention: the pose target is not changed by a shift: moving the crop window over the same
    photo leaves the object's rotation in the camera frame as it is (both target conventions
    are functions of that rotation), as a detection box a few pixels off does. Colour jitter
    does not touch geometry.
Convention: colour factors are drawn uniformly from ``[1 - b, 1 + b]`` (torchvision's
    ``ColorJitter`` ranges) and applied in the fixed order brightness, contrast, saturation,
    each the image blended with black, with its mean grey level, and with its greyscale image
    (ITU-R 601 weights), clamped to [0, 1] after each: per image the same as torchvision's
    ``adjust_brightness``, ``adjust_contrast``, ``adjust_saturation`` (tested).

Seeds: the train loop draws a step's parameters from a ``torch.Generator`` seeded by (seed,
trial, epoch, step, :data:`posepipe.training.seeds.AUGMENT_STREAM`), apart from the global RNG (dropout), for the whole
batch of every category (:func:`rows_of_categories` picks a process's rows), so one process and
several processes (torch.distributed) augment every sample alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torchvision.transforms.v2 import functional as TF

from posepipe.training.config import AugmentConfig
from posepipe.training.devices import host_to_device


@dataclass
class AugmentParams:
    """Per-image parameters: ``shift`` (N, 2) int64 (dx, dy) pixels; ``brightness``,
    ``contrast``, ``saturation`` (N,) float32 factors (1: unchanged)."""

    shift: torch.Tensor
    brightness: torch.Tensor
    contrast: torch.Tensor
    saturation: torch.Tensor

    def __len__(self) -> int:
        return self.shift.shape[0]

    def select(self, rows: torch.Tensor) -> AugmentParams:
        return AugmentParams(self.shift[rows], self.brightness[rows], self.contrast[rows], self.saturation[rows])


def identity_params(n: int) -> AugmentParams:
    """Parameters that change nothing."""
    ones = torch.ones(n)
    return AugmentParams(torch.zeros(n, 2, dtype=torch.int64), ones, ones.clone(), ones.clone())


def sample_augmentation(config: AugmentConfig, n: int, generator: torch.Generator) -> AugmentParams:
    """Parameters of ``n`` images. Every range is drawn, in a fixed order (shift, brightness,
    contrast, saturation), whether it is zero or not, so turning one on leaves the others' draws
    as they were."""
    shift = torch.randint(-config.shift, config.shift + 1, (n, 2), generator=generator)
    factors = []
    for b in (config.brightness, config.contrast, config.saturation):
        u = torch.rand(n, generator=generator)
        factors.append((1.0 - b) + 2.0 * b * u if b else torch.ones(n))
    return AugmentParams(shift, *factors)


def rows_of_categories(categories: list[int], per_category: int) -> torch.Tensor:
    """The rows of a whole batch (every category, ``per_category`` consecutive rows each, in
    class order: :func:`posepipe.datasets.sampler.epoch_batches`) that a process training
    ``categories`` holds, in its batch's order."""
    return torch.cat([torch.arange(c * per_category, (c + 1) * per_category) for c in categories])


def _blend(images: torch.Tensor, other: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    f = factor.to(images.dtype).view(-1, 1, 1, 1)
    return (f * images + (1.0 - f) * other).clamp_(0.0, 1.0)


def shift_images(images: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Each image moved by its (dx, dy), edges replicated (the Convention above)."""
    n, c, h, w = images.shape
    shift = host_to_device(shift, images.device)
    rows = (torch.arange(h, device=images.device)[None, :] - shift[:, 1:2]).clamp_(0, h - 1)
    cols = (torch.arange(w, device=images.device)[None, :] - shift[:, 0:1]).clamp_(0, w - 1)
    batch = torch.arange(n, device=images.device)[:, None, None, None]
    channel = torch.arange(c, device=images.device)[None, :, None, None]
    return images[batch, channel, rows[:, None, :, None], cols[:, None, None, :]]


def apply_augmentation(images: torch.Tensor, params: AugmentParams) -> torch.Tensor:
    """``images`` (N, 3, S, S) float in [0, 1] with ``params`` applied: shift, then brightness,
    contrast, saturation (an operation whose factors are all 1 is skipped). ``params`` are on the
    host, where they are drawn: the checks read no value from the GPU, and each row of factors is
    copied to it without blocking."""
    if len(params) != images.shape[0]:
        raise ValueError(f"{len(params)} parameter rows for {images.shape[0]} images")
    out = images
    if bool((params.shift != 0).any()):
        out = shift_images(out, params.shift)
    if bool((params.brightness != 1).any()):
        black = torch.zeros((), dtype=out.dtype, device=out.device)
        out = _blend(out, black, host_to_device(params.brightness, out.device))
    if bool((params.contrast != 1).any()):
        grey_mean = TF.rgb_to_grayscale(out).mean(dim=(-3, -2, -1), keepdim=True)
        out = _blend(out, grey_mean, host_to_device(params.contrast, out.device))
    if bool((params.saturation != 1).any()):
        out = _blend(out, TF.rgb_to_grayscale(out), host_to_device(params.saturation, out.device))
    return out
