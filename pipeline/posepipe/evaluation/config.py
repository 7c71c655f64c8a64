"""The evaluate stage's settings as typed, frozen objects, built once from the effective manifest.

``stages/evaluate.py`` builds an :class:`EvaluateConfig` with :meth:`EvaluateConfig.from_manifest`
and hands it (or plain values of it) to :mod:`posepipe.evaluation.sources`; nothing below the
stage reads the manifest. Keys, types and ranges: ``manifests/evaluate.toml``, checked by the
manifest machinery (:mod:`posepipe.core.manifest`).
"""

from __future__ import annotations

from dataclasses import dataclass

from posepipe.names import conventions_of


@dataclass(frozen=True)
class DetectionsConfig:
    """``[detections]``: the detected boxes to score and how (``path`` empty: none)."""

    path: str
    format: str  # r4cnn | vk | csv
    image_list: str
    iou: float
    avp_bins: tuple[int, ...]
    crop_mode: str  # how the boxes are cut for a predictor: stretch | pad

    @classmethod
    def from_table(cls, table: dict) -> DetectionsConfig:
        return cls(path=table["path"], format=table["format"], image_list=table["image_list"], iou=table["iou"],
                   avp_bins=tuple(int(k) for k in table["avp_bins"]), crop_mode=table["crop_mode"])


@dataclass(frozen=True)
class EvaluateConfig:
    """What to score (a ``run``, a ``predictions`` file and / or detections), on which split, in
    which conventions, and where the predictors run."""

    run: str  # a run under runs/ ("": none)
    split: str
    test_set: str  # a name of posepipe.evaluation.test_sets.NAMES
    error: str  # geodesic | spectral-norm (posepipe.evaluation.metrics.ERRORS)
    convention: str  # camera | paper | both
    predictions: str  # a predictions file made elsewhere ("": none)
    name: str
    device: str
    batch_size: int
    detections: DetectionsConfig

    @classmethod
    def from_manifest(cls, manifest: dict) -> EvaluateConfig:
        return cls(run=manifest["run"], split=manifest["split"], test_set=manifest["test_set"],
                   error=manifest["error"], convention=manifest["convention"],
                   predictions=manifest["predictions"], name=manifest["name"], device=manifest["device"],
                   batch_size=manifest["batch_size"], detections=DetectionsConfig.from_table(manifest["detections"]))

    @property
    def conventions(self) -> list[str]:
        """The conventions scored (:func:`posepipe.names.conventions_of`)."""
        return conventions_of(self.convention)
