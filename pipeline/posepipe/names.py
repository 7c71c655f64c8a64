"""The names every layer shares: models, representations, conventions, crop modes, backbones, sources.

One torch-free module with no posepipe imports, so that stages (their CLI choices and checks),
models/, training/, evaluation/ and report/ can all import it without pulling torch, OpenCV or
each other. It lives at the package root (``posepipe.names``) rather than in ``core/`` because
``core/`` is the machinery (registry, executor, manifests) and these are the vocabulary of the
domain; nothing here may import anything from posepipe. To add a name (a backbone, a model),
extend its tuple here; every ``choices=`` and ``Check`` reads it from here.
"""

from __future__ import annotations

# The paper's 17 models (``posepipe train MODEL``); "+" = one Delta network per bin.
MODELS = ("re", "rg", "c", "ms", "ms+", "mg", "mg+", "mr", "mr+", "mp", "mp+", "mx", "mx+", "mxp", "mxp+",
          "mle", "mle+")
# Models whose losses use the exponential / logarithm maps: no quaternion variant.
AXIS_ANGLE_ONLY = ("mr", "mr+", "mle", "mle+")
# Models with no pose dictionary (pure regression).
DICTIONARY_FREE = ("re", "rg")


def model_network(model: str) -> str:
    """The network ``model`` trains: ``regression`` (re, rg), ``classification`` (c), ``bin-delta``
    (one Delta network) or ``bin-delta-per-bin`` (the + models). A warm-up model must train the
    same network as the model it starts."""
    if model in DICTIONARY_FREE:
        return "regression"
    if model == "c":
        return "classification"
    return "bin-delta-per-bin" if model.endswith("+") else "bin-delta"

# Pose representations of the regression / Delta outputs.
REPRS = ("axis-angle", "quaternion")
# Every (model, repr) pair trained (run names are ``<model>-<repr>``, e.g. ``mg+-axis-angle``).
MODEL_VARIANTS = tuple((m, r) for m in MODELS for r in REPRS if r == "axis-angle" or m not in AXIS_ANGLE_ONLY)

# Rotation conventions (see the ``Convention:`` lines of posepipe.geometry.so3):
# camera = Rz(-theta) Rx(90 + elevation) Rz(-azimuth), paper = Rz(theta) Rx(elevation) Rz(azimuth).
CONVENTIONS = ("camera", "paper")
CONVENTION_CHOICES = CONVENTIONS + ("both",)  # what evaluate / report score or show

# The viewpoint angles of every record, crop and prediction, in degrees (posepipe.geometry.so3).
ANGLE_KEYS = ("azimuth", "elevation", "theta")


def convention_suffix(convention: str) -> str:
    """How a stored name says its convention: nothing for ``camera`` (posepipe's own), ``_paper``
    for ``paper`` (``rotation`` / ``rotation_paper``, ``rotvec`` / ``rotvec_paper``, ...)."""
    if convention not in CONVENTIONS:
        raise ValueError(f"unknown convention {convention!r}: one of {', '.join(CONVENTIONS)}")
    return "" if convention == "camera" else "_paper"


def conventions_of(choice: str) -> list[str]:
    """A convention choice (``camera`` | ``paper`` | ``both``) as the list of conventions it names."""
    if choice not in CONVENTION_CHOICES:
        raise ValueError(f"unknown convention {choice!r}: one of {', '.join(CONVENTION_CHOICES)}")
    return list(CONVENTIONS) if choice == "both" else [choice]

# Crop modes (posepipe.geometry.crops): plain cuts of a box, and the perspective crop.
PLAIN_CROP_MODES = ("stretch", "pad")
CROP_MODES = PLAIN_CROP_MODES + ("perspective",)

# Image backbones of the pose networks (posepipe.models.backbones).
BACKBONES = ("resnet50", "resnet18", "vgg13_bn", "small", "small_flat", "resnet18_s2")
# Those whose channel width is a setting (``network.width``): the first block's channels, doubled
# twice; a multiple of WIDTH_MULTIPLE (their GroupNorm's groups).
WIDTH_BACKBONES = ("small", "small_flat")
WIDTH_MULTIPLE = 8


def width_problem(backbone: str, width) -> str:
    """What is wrong with ``network.width = width`` for ``backbone`` ('' when nothing): 0 is the
    network's own width; a width is a positive multiple of WIDTH_MULTIPLE, for WIDTH_BACKBONES only."""
    if isinstance(width, bool) or not isinstance(width, int) or width < 0:
        return f"network.width must be a whole number of channels (0: the network's own), got {width!r}"
    if width and backbone not in WIDTH_BACKBONES:
        return f"network.width is a setting of the {' and '.join(WIDTH_BACKBONES)} networks, not of {backbone}"
    if width % WIDTH_MULTIPLE:
        return f"network.width must be a multiple of {WIDTH_MULTIPLE} (GroupNorm's groups), got {width}"
    return ""

PRECISIONS = ("auto", "fp32", "bf16")
DEVICES = ("auto", "cpu", "cuda")

# Training image sources (``train.source``): Render-for-CNN renders, real crops (+ jitter).
TRAIN_SOURCES = ("rendered", "real")
# Image sources of a PASCAL3D+ release.
PASCAL3D_SOURCES = ("imagenet", "pascal")
# What ``posepipe evaluate`` scores (``metrics.json`` ``source``).
EVALUATION_SOURCES = ("run", "predictions", "detections")
