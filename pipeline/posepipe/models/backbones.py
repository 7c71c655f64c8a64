"""Feature networks shared by all categories: torchvision models without their last layer.

``resnet50`` (the paper's, 2048-d), ``resnet18`` (512-d), ``vgg13_bn`` (the classifier without
its last layer: 4096-d), ``small`` (a 4-block CNN with GroupNorm, 4 x its width: 128-d at its
default width of 32 channels, ``network.width``; for tests), and two CPU networks for small inputs
(48-96 px) trained from scratch: ``small_flat`` (the small CNN with its last feature map
flattened into Linear(4 x width x (S/16)^2, 512) + ReLU instead of a global
average, 512-d: the part's position in the image stays in the feature) and ``resnet18_s2``
(torchvision's ResNet-18 with a 3x3 stride-2 stem and no max-pool, 512-d). Weights:
``pretrained`` is the name of a torchvision weights enum member (``IMAGENET1K_V1``,
``IMAGENET1K_V2``, ``DEFAULT``; loading them needs torchvision's cache or the network), ``auto``
(the train manifest's default, :func:`resolve_pretrained`: the paper's ImageNet
``IMAGENET1K_V1`` for the torchvision backbones unless a ``weights`` file is given, none for
``small``) or ``none`` / empty (random initialisation, on purpose), ``weights`` a state_dict
file (of the feature network, or of the full torchvision model: its last layer's keys are
dropped). Images: uint8 RGB, resized to ``image_size`` and normalised with the ImageNet mean and
standard deviation (what torchvision's weights expect; the small CNN uses the same).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from posepipe.core.errors import InputError
from posepipe.names import BACKBONES, WIDTH_MULTIPLE, width_problem

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
DEFAULT_IMAGE_SIZE = {"resnet50": 224, "resnet18": 224, "vgg13_bn": 224, "small": 64, "small_flat": 48,
                      "resnet18_s2": 64}
# small's: 4 x its width (build_backbone)
FEATURE_DIM = {"resnet50": 2048, "resnet18": 512, "vgg13_bn": 4096, "small_flat": 512, "resnet18_s2": 512}
SMALL_WIDTH = 32  # the default channel width of small and small_flat (names.WIDTH_BACKBONES)
# keys of the removed last layer in a full torchvision state_dict
_LAST_LAYER = {"resnet50": ("fc.",), "resnet18": ("fc.",), "vgg13_bn": ("classifier.6.",), "small": (),
               "small_flat": (), "resnet18_s2": ("fc.",)}
# networks that precision "auto" keeps in fp32: the small CNN (GroupNorm and global average pooling
# gain nothing sure from bf16, and the tests that train it have their tolerances in fp32); small_flat
# gains from bf16 at equal accuracy (docs/train.md, bench/train.py)
FP32_BY_DEFAULT = ("small",)
# our own networks: no torchvision weights exist for them
UNTRAINED_ONLY = ("small", "small_flat", "resnet18_s2")


@dataclass(frozen=True)
class BackboneSpec:
    name: str
    feature_dim: int
    image_size: int
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD


def small_cnn(width: int = SMALL_WIDTH) -> nn.Sequential:
    """Four conv 3x3 - GroupNorm - ReLU - maxpool blocks and a global average: 4*width features.

    GroupNorm, not BatchNorm: its output does not depend on the other samples of the batch, so
    sharding a batch across processes (torch.distributed) gives the single-process result.
    Each block pools before its ReLU: max and ReLU commute, so the outputs and gradients are
    bit for bit those of ReLU then pool (tested), with the ReLU and its backward on a quarter of
    the values.
    """
    layers: list[nn.Module] = []
    channels = [3, width, 2 * width, 4 * width, 4 * width]
    for a, b in zip(channels[:-1], channels[1:]):
        layers += [nn.Conv2d(a, b, 3, padding=1, bias=False), nn.GroupNorm(WIDTH_MULTIPLE, b), nn.MaxPool2d(2),
                   nn.ReLU(inplace=True)]
    layers += [nn.AdaptiveAvgPool2d(1), nn.Flatten()]
    return nn.Sequential(*layers)


PAPER_PRETRAINED = "IMAGENET1K_V1"  # the paper fine-tunes the PyTorch model zoo's ImageNet ResNet-50
NO_WEIGHTS = ("", "none")


def resolve_pretrained(name: str, pretrained: str, weights: str | Path = "") -> str:
    """The torchvision weights to load ('' for none): ``auto`` is ``IMAGENET1K_V1`` for the
    torchvision backbones without a ``weights`` file, none for our own networks
    (:data:`UNTRAINED_ONLY`) or with one."""
    if pretrained == "auto":
        return "" if name in UNTRAINED_ONLY or weights else PAPER_PRETRAINED
    return "" if pretrained in NO_WEIGHTS else pretrained


def _weights_enum(name: str, pretrained: str):
    import torchvision

    try:
        enum = torchvision.models.get_model_weights(name)
        return enum.DEFAULT if pretrained == "DEFAULT" else enum[pretrained]
    except KeyError:
        names = ", ".join(["DEFAULT"] + [w.name for w in torchvision.models.get_model_weights(name)])
        raise InputError(f"unknown torchvision weights {pretrained!r} for {name}", hint=f"one of {names}") from None


def pretrained_cache_path(name: str, pretrained: str) -> Path:
    """Where torch's hub cache holds (or would hold) these torchvision weights
    (``$TORCH_HOME/hub/checkpoints/<file of the URL>``, as ``torch.hub.load_state_dict_from_url``)."""
    import torch.hub

    url = _weights_enum(name, pretrained).url
    return Path(torch.hub.get_dir()) / "checkpoints" / Path(url.split("?")[0]).name


def ensure_pretrained(name: str, pretrained: str, weights: str | Path = "") -> Path | None:
    """Make sure the weights that :func:`build_backbone` will load are in torch's cache
    (downloading them if they are not); call it before any work. One :class:`InputError` line
    otherwise: which weights, where torch looked, and the two ways on. None: nothing to load."""
    if name not in BACKBONES:
        raise InputError(f"unknown backbone {name!r}", hint=f"one of {', '.join(BACKBONES)}")
    chosen = resolve_pretrained(name, pretrained, weights)
    if not chosen:
        return None
    if name in UNTRAINED_ONLY:
        raise InputError(f"the {name} network has no torchvision weights",
                         hint="use --weights FILE or --pretrained none")
    import torch.hub

    path = pretrained_cache_path(name, chosen)
    if path.is_file():
        return path
    url = _weights_enum(name, chosen).url
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.hub.download_url_to_file(url, str(path), progress=False)
    except Exception as exc:  # urllib's URLError/HTTPError are OSErrors; others on a broken proxy
        reason = (str(getattr(exc, "reason", "") or exc).strip().splitlines()[0][:120] if str(exc)
                  else type(exc).__name__)
        raise InputError(f"ImageNet weights {name}.{chosen} are not in torch's cache ({path}) and could not be "
                         f"downloaded ({reason})",
                         hint="pass a saved state_dict with --weights FILE, or --pretrained none to train from "
                              "scratch on purpose") from None
    return path


def small_flat_cnn(image_size: int, width: int = SMALL_WIDTH, features: int = 512) -> nn.Sequential:
    """The small CNN's four blocks, then its last feature map (4*width, S/16, S/16) flattened
    into ``Linear(4 * width * (S // 16) ** 2, features)`` + ReLU: the position of a part in the
    image stays in the feature (a global average discards it)."""
    if image_size < 16:
        raise InputError(f"small_flat needs inputs of at least 16 px, got {image_size}")
    blocks = list(small_cnn(width))[:-2]  # without the global average and its Flatten
    side = image_size
    for _ in range(4):
        side //= 2  # MaxPool2d(2) floors
    return nn.Sequential(*blocks, nn.Flatten(), nn.Linear(4 * width * side * side, features), nn.ReLU(inplace=True))


def resnet18_s2() -> nn.Module:
    """torchvision's ResNet-18 (random init) with ``conv1`` 3x3 stride 2 and no max-pool: a
    48-96 px input keeps 4x the spatial resolution of the ImageNet stem (7x7 s2 + pool)."""
    import torchvision

    net = torchvision.models.resnet18(weights=None)
    net.conv1 = nn.Conv2d(3, 64, 3, stride=2, padding=1, bias=False)
    nn.init.kaiming_normal_(net.conv1.weight, mode="fan_out", nonlinearity="relu")  # as torchvision does
    net.maxpool = nn.Identity()
    net.fc = nn.Identity()
    return net


def _torchvision_model(name: str, pretrained: str):
    import torchvision

    weights = _weights_enum(name, pretrained) if pretrained else None
    if weights is not None:
        ensure_pretrained(name, pretrained)
    try:
        return torchvision.models.get_model(name, weights=weights)
    except (OSError, RuntimeError, ValueError) as exc:  # a damaged cache file
        raise InputError(f"cannot load torchvision weights {name}.{pretrained} from "
                         f"{pretrained_cache_path(name, pretrained)}: {str(exc).splitlines()[0][:160]}",
                         hint="pass a saved state_dict with --weights FILE, or --pretrained none") from None


def build_backbone(name: str, pretrained: str = "", weights: str | Path = "", freeze: bool = False,
                   image_size: int = 0, width: int = 0) -> tuple[nn.Module, BackboneSpec]:
    """The feature network and its spec (feature size, input size, normalisation); ``width``:
    the channel width of ``small`` and ``small_flat`` (0: :data:`SMALL_WIDTH`; :func:`posepipe.names.width_problem`)."""
    if name not in BACKBONES:
        raise InputError(f"unknown backbone {name!r}", hint=f"one of {', '.join(BACKBONES)}")
    problem = width_problem(name, width)
    if problem:
        raise InputError(problem)
    width = width or SMALL_WIDTH
    pretrained = resolve_pretrained(name, pretrained, weights)
    if pretrained and name in UNTRAINED_ONLY:
        raise InputError(f"the {name} network has no torchvision weights",
                         hint="use --weights FILE or --pretrained none")
    if name == "small":
        net: nn.Module = small_cnn(width)
    elif name == "small_flat":
        net = small_flat_cnn(image_size or DEFAULT_IMAGE_SIZE[name], width)
    elif name == "resnet18_s2":
        net = resnet18_s2()
    else:
        net = _torchvision_model(name, pretrained)
        if name.startswith("resnet"):
            net.fc = nn.Identity()
        else:
            net.classifier[6] = nn.Identity()
    if weights:
        load_backbone_weights(net, name, Path(weights))
    if freeze:
        for p in net.parameters():
            p.requires_grad_(False)
    features = 4 * width if name == "small" else FEATURE_DIM[name]
    spec = BackboneSpec(name, features, image_size or DEFAULT_IMAGE_SIZE[name])
    return net, spec


def load_backbone_weights(net: nn.Module, name: str, path: Path) -> None:
    """Load a state_dict file into the feature network; a full model's last layer is ignored."""
    if not path.is_file():
        raise InputError("weights file not found", path=path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a foreign file
        raise InputError(f"not a torch state_dict file: {exc.__class__.__name__}", path=path) from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise InputError("holds no state_dict (a dict of tensors)", path=path)
    state = {k: v for k, v in state.items() if not k.startswith(_LAST_LAYER[name])}
    try:
        result = net.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # shape mismatches
        first = str(exc).strip().splitlines()[1:2] or [str(exc)]
        raise InputError(f"state_dict does not fit the {name} feature network: {first[0].strip()}", path=path,
                         hint=f"save the state_dict of a torchvision {name}") from None
    if result.missing_keys or result.unexpected_keys:
        raise InputError(f"state_dict does not fit the {name} feature network: "
                         f"{len(result.missing_keys)} missing keys (e.g. {result.missing_keys[:2]}), "
                         f"{len(result.unexpected_keys)} unexpected (e.g. {result.unexpected_keys[:2]})", path=path,
                         hint=f"save the state_dict of a torchvision {name}")
