"""The train stage's settings as typed, frozen objects, built once from the effective manifest.

``stages/train.py`` builds a :class:`TrainConfig` with :meth:`TrainConfig.from_manifest` and
hands it (or plain values of it) to :mod:`posepipe.training.run` and the layers below; nothing
below the stage reads the manifest. The manifest machinery (:mod:`posepipe.core.manifest`) has
already checked every key's type and range; :meth:`TrainConfig.check` adds the rules that join
several keys (a model and its representation, its warm-up model, its K), each one
:class:`~posepipe.core.errors.InputError` line. What a run records of its settings (``run.json``,
each trial's ``manifest.json``) is the effective manifest itself: :meth:`TrainConfig.recorded`.

The tables and keys are those of ``manifests/train.toml`` (documented there and in docs/train.md).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from posepipe.core.errors import InputError
from posepipe.models.kinds import ModelKind, model_kind
from posepipe.names import AXIS_ANGLE_ONLY, model_network, width_problem

RULE_GAMMA = "dictionary"  # loss.gamma: the dictionary's own gamma, which must be the paper's rule
MONITOR_SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class DataConfig:
    """``[data]``: which images, how many a batch and how they are read (the file paths are the
    stage's inputs)."""

    sources: str  # both | rendered | real
    classes: tuple[str, ...]  # empty: every class present in all sources
    per_category: int  # r: samples of each source per category and batch
    steps_per_epoch: int  # 0: one pass over the largest category's real samples
    workers: int | str  # DataLoader worker processes, or "auto" (posepipe.training.devices.loader_workers)
    preload: str | bool  # auto | True | False
    preload_max_mb: float
    dictionary_per_class: bool  # the dictionary the run needs: one per class, or one shared by all classes
    prefetch: int = 2  # batches each worker prepares ahead
    persistent: bool = True  # workers live across a trial's epochs
    pin_memory: bool = True  # on CUDA: batches in page-locked memory, copied to the GPU without blocking

    @classmethod
    def from_table(cls, table: dict) -> DataConfig:
        return cls(sources=table["sources"], classes=tuple(table["classes"]), per_category=table["per_category"],
                   steps_per_epoch=table["steps_per_epoch"], workers=table["workers"], preload=table["preload"],
                   preload_max_mb=table["preload_max_mb"], prefetch=table["prefetch"],
                   persistent=table["persistent"], pin_memory=table["pin_memory"],
                   dictionary_per_class=table["dictionary_per_class"])

    def preloads(self, nbytes: int) -> bool:
        """Whether training images of ``nbytes`` are read into memory once (``preload``)."""
        if self.preload == "auto":
            return nbytes <= self.preload_max_mb * (1 << 20)
        return bool(self.preload)


@dataclass(frozen=True)
class NetworkConfig:
    """``[network]``: the feature network, its weights and the pose networks' widths."""

    backbone: str
    pretrained: str
    weights: str
    freeze: bool
    image_size: int  # 0: the backbone's (:attr:`input_size`)
    width: int  # channels of small / small_flat's first block (0: theirs, 32; posepipe.models.backbones)
    head_widths: tuple[int, ...]
    bin_delta_width: int
    batch_statistics: str  # source | batch | category (manifests/train.toml)

    @classmethod
    def from_table(cls, table: dict) -> NetworkConfig:
        return cls(backbone=table["backbone"], pretrained=table["pretrained"], weights=table["weights"],
                   freeze=table["freeze"], image_size=table["image_size"], width=table["width"],
                   head_widths=tuple(table["head_widths"]),
                   bin_delta_width=table["bin_delta_width"], batch_statistics=table["batch_statistics"])

    @property
    def input_size(self) -> int:
        """The network's input size in pixels: ``image_size``, or the backbone's default."""
        from posepipe.models.backbones import DEFAULT_IMAGE_SIZE

        return self.image_size or DEFAULT_IMAGE_SIZE[self.backbone]


@dataclass(frozen=True)
class LossConfig:
    """``[loss]``: K, the weights of the loss terms, the soft labels' gamma and the warm-up."""

    k: int
    alpha: float
    gamma: float | str  # a number, or RULE_GAMMA
    warmup_model: str  # "": none
    warmup_epochs: int
    warmup_alpha: float

    @classmethod
    def from_table(cls, table: dict) -> LossConfig:
        return cls(k=table["k"], alpha=table["alpha"], gamma=table["gamma"], warmup_model=table["warmup_model"],
                   warmup_epochs=table["warmup_epochs"], warmup_alpha=table["warmup_alpha"])


@dataclass(frozen=True)
class OptimConfig:
    """``[optim]``: the optimiser and the learning-rate schedule."""

    name: str  # adam | adamw
    lr: float
    schedule: str  # epoch | cosine
    lr_decay: float
    warmup_steps: int
    restart_per_phase: bool
    beta1: float
    beta2: float
    eps: float
    weight_decay: float

    @classmethod
    def from_table(cls, table: dict) -> OptimConfig:
        return cls(name=table["name"], lr=table["lr"], schedule=table["schedule"], lr_decay=table["lr_decay"],
                   warmup_steps=table["warmup_steps"], restart_per_phase=table["restart_per_phase"],
                   beta1=table["beta1"], beta2=table["beta2"], eps=table["eps"], weight_decay=table["weight_decay"])


@dataclass(frozen=True)
class AugmentConfig:
    """Ranges of the augmentation (``[augment]``; :mod:`posepipe.training.augment`).

    ``shift``: largest |dx|, |dy| in pixels; ``brightness`` / ``contrast`` / ``saturation``:
    ``b`` of the factor range ``[1 - b, 1 + b]``, in [0, 1]. Zero turns one off.
    """

    shift: int = 0
    brightness: float = 0.0
    contrast: float = 0.0
    saturation: float = 0.0

    @classmethod
    def from_table(cls, table: dict) -> AugmentConfig:
        return cls(shift=int(table["shift"]), brightness=float(table["brightness"]),
                   contrast=float(table["contrast"]), saturation=float(table["saturation"]))

    @property
    def active(self) -> bool:
        return bool(self.shift or self.brightness or self.contrast or self.saturation)


@dataclass(frozen=True)
class MonitorConfig:
    """``[monitor]``: the held-out error during training (the crops file is the stage's input)."""

    every: int  # 0: off
    splits: tuple[str, ...]
    objects: int  # 0: every crop of a split

    @classmethod
    def from_table(cls, table: dict) -> MonitorConfig:
        return cls(every=table["every"], splits=tuple(table["splits"]), objects=table["objects"])


@dataclass(frozen=True)
class DictionaryNeed:
    """The pose dictionary a run reads: K key poses of its representation and target convention,
    soft labels of ``gamma`` (0: the paper's rule ``0.5 / min_{i != j} d(z_i, z_j)^2``, also when the
    run uses no soft labels), one per class or one shared by all classes."""

    k: int
    repr: str
    convention: str
    gamma: float
    per_class: bool

    def describe(self) -> str:
        """``K = 16, axis-angle, camera convention, gamma by the paper's rule, shared by all classes``."""
        gamma = f"gamma {self.gamma:g}" if self.gamma else "gamma by the paper's rule"
        return (f"K = {self.k}, {self.repr}, {self.convention} convention, {gamma}, "
                + ("one per class" if self.per_class else "shared by all classes"))


@dataclass(frozen=True)
class TrainConfig:
    """Every setting of one train run; ``recorded_json`` is the effective manifest it was built
    from, as JSON text (what the run writes of its settings)."""

    model: str
    repr: str
    convention: str
    name: str
    seed: int
    trials: int
    epochs: int
    device: str
    precision: str
    threads: int
    compile: bool | str  # true, false or "auto" (posepipe.training.loop.resolve_compile)
    data: DataConfig
    network: NetworkConfig
    loss: LossConfig
    optim: OptimConfig
    augment: AugmentConfig
    monitor: MonitorConfig
    recorded_json: str = field(repr=False)

    @classmethod
    def from_manifest(cls, manifest: dict) -> TrainConfig:
        """The config of a train manifest (``stages/train.py``'s effective manifest), checked."""
        config = cls(model=manifest["model"], repr=manifest["repr"], convention=manifest["convention"],
                     name=manifest["name"], seed=manifest["seed"], trials=manifest["trials"],
                     epochs=manifest["epochs"], device=manifest["device"], precision=manifest["precision"],
                     threads=manifest["threads"], compile=manifest["compile"],
                     data=DataConfig.from_table(manifest["data"]),
                     network=NetworkConfig.from_table(manifest["network"]),
                     loss=LossConfig.from_table(manifest["loss"]), optim=OptimConfig.from_table(manifest["optim"]),
                     augment=AugmentConfig.from_table(manifest["augment"]),
                     monitor=MonitorConfig.from_table(manifest["monitor"]),
                     recorded_json=json.dumps(manifest, sort_keys=True))
        config.check()
        return config

    def recorded(self) -> dict:
        """The effective manifest (a fresh dict), for the files that record it."""
        return json.loads(self.recorded_json)

    @property
    def kind(self) -> ModelKind:
        return model_kind(self.model)

    @property
    def key_poses(self) -> int:
        """K of the run's pose dictionary (``loss.k``), 0 for the models without one."""
        return self.loss.k if self.kind.uses_dictionary else 0

    @property
    def soft_labels(self) -> bool:
        """Whether a loss of the run (the model's or its warm-up model's) uses soft labels."""
        warm = self.loss.warmup_model
        return self.kind.uses_soft_labels or (bool(warm) and model_kind(warm).uses_soft_labels)

    @property
    def dictionary_need(self) -> DictionaryNeed | None:
        """The pose dictionary of the run (None for re, rg): ``loss.k``, the run's representation and
        convention, the gamma of its soft labels where a loss of the run uses them
        (:attr:`soft_labels`; ``loss.gamma = "dictionary"`` is the rule, 0), and
        ``data.dictionary_per_class``."""
        if not self.kind.uses_dictionary:
            return None
        gamma = self.loss.gamma
        soft_gamma = 0.0 if not self.soft_labels or gamma == RULE_GAMMA else float(gamma)
        return DictionaryNeed(k=self.loss.k, repr=self.repr, convention=self.convention, gamma=soft_gamma,
                              per_class=self.data.dictionary_per_class)

    def check(self) -> None:
        """The rules between keys, each an :class:`InputError` line naming the manifest."""
        model = self.model
        if self.repr == "quaternion" and model in AXIS_ANGLE_ONLY:
            raise InputError(f"model {model} is defined for axis-angle only (it uses the exponential map)",
                             path="manifest", hint="use --repr axis-angle")
        if self.loss.warmup_model:
            check_warmup_network(self.loss.warmup_model, model, "manifest")
        gamma = self.loss.gamma
        if isinstance(gamma, str) and gamma != RULE_GAMMA:
            raise InputError(f"loss.gamma must be a number or \"dictionary\" (the dictionary's rule gamma), got "
                             f"{gamma!r}", path="manifest")
        workers = self.data.workers
        if isinstance(workers, str) and workers != "auto":
            raise InputError(f"data.workers must be a number of processes or \"auto\", got {workers!r}",
                             path="manifest")
        problem = width_problem(self.network.backbone, self.network.width)
        if problem:
            raise InputError(problem, path="manifest")
        widths = self.network.head_widths
        if not all(isinstance(w, int) and not isinstance(w, bool) and w > 0 for w in widths):
            raise InputError(f"network.head_widths must be positive integers, got {list(widths)!r}", path="manifest")
        # data.classes are checked against the training files' classes (posepipe.training.data)
        for split in self.monitor.splits:
            if split not in MONITOR_SPLITS:
                raise InputError(f"monitor.splits: unknown split {split!r}", path="manifest", hint="train, val or test")
        if self.kind.uses_dictionary and self.loss.k < 2:
            raise InputError(f"model {model} needs loss.k >= 2 key poses", path="manifest")


def check_warmup_network(warm: str, model: str, path: Path | str, prefix: str = "") -> None:
    """An :class:`InputError` (naming ``path``, message after ``prefix``) unless the warm-up model
    ``warm`` trains the same network as ``model`` (:func:`posepipe.names.model_network`)."""
    if model_network(warm) != model_network(model):
        raise InputError(f"{prefix}warm-up model {warm} trains a {model_network(warm)} network, model {model} a "
                         f"{model_network(model)} one", path=path,
                         hint="re before rg; ms before mg, mr, mp, mx, mxp, mle; ms+ before their + models")
