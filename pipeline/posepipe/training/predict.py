"""Load a trained model and predict rotations (the API the evaluate stage uses).

``load_predictor(trial_dir, device="cpu")`` reads ``trial_dir/model.pt`` (written by the train
stage, see ``stages/train.py``) and returns a :class:`Predictor` with ``image_size``,
``convention``, ``classes``, ``repr``, ``model`` and
``predict(images, classes, batch_size=64) -> {"rotation", "probabilities"}``.

Convention: ``rotation`` (N, 3, 3) float64, object-to-camera, in the run's target convention,
    camera or paper (posepipe.geometry); ``probabilities``
    (N, K) float64 softmax of the Bin / classification network over the category's K key
    poses, None for the regression models ``re`` / ``rg``.
Images: uint8 RGB (N, S, S, 3), any S (resized to ``image_size`` with OpenCV as in training).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from posepipe.core.errors import InputError
from posepipe.names import ANGLE_KEYS, CONVENTIONS, convention_suffix


class Predictor:
    def __init__(self, network, device):
        self.network = network.eval()
        self.device = device
        config = network.config
        self.config = config
        self.model, self.repr, self.convention = config["model"], config["repr"], config["convention"]
        self.classes: list[str] = list(config["classes"])
        self.image_size: int = int(config["image_size"])
        self.k: int = int(config["k"])

    def predict(self, images, classes, batch_size: int = 64) -> dict:
        import torch

        from posepipe.io.images import resize_images
        from posepipe.models.heads import GroupLayout
        from posepipe.models.losses import model_kind, predict_rotmat

        images = np.asarray(images)
        if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
            raise InputError(f"images must be uint8 (N, S, S, 3), got {images.dtype} {images.shape}")
        classes = list(classes)
        if len(classes) != len(images):
            raise InputError(f"{len(images)} images but {len(classes)} classes")
        index = {c: i for i, c in enumerate(self.classes)}
        unknown = sorted({c for c in classes if c not in index})
        if unknown:
            raise InputError(f"the model was not trained on class {unknown[0]!r}",
                             hint=f"it knows {', '.join(self.classes)}")
        category = np.array([index[c] for c in classes], dtype=np.int64)
        family = model_kind(self.model).family
        rotations = np.empty((len(images), 3, 3), dtype=np.float64)
        probabilities = None if family == "regression" else np.empty((len(images), self.k), dtype=np.float64)
        with torch.no_grad():
            for start in range(0, len(images), batch_size):
                chunk = resize_images(images[start:start + batch_size], self.image_size)
                x = self.network.normalise(torch.from_numpy(np.ascontiguousarray(chunk)).to(self.device))
                host = torch.from_numpy(category[start:start + batch_size])
                cat = host.to(self.device)
                outputs = self.network(x, cat, GroupLayout(host, self.network.head.categories, self.device))
                centers = self.network.centers[cat] if self.k else None
                # float64 for the last geometric step, as the evaluation measures small angles
                outputs64 = {key: v.double() for key, v in outputs.items()}
                r = predict_rotmat(self.model, self.repr, outputs64, None if centers is None else centers.double())
                rotations[start:start + len(chunk)] = r.cpu().numpy()
                if probabilities is not None:
                    probabilities[start:start + len(chunk)] = torch.softmax(outputs64["logits"], -1).cpu().numpy()
        return {"rotation": rotations, "probabilities": probabilities}


def load_predictor(trial_dir, device: str = "cpu") -> Predictor:
    """The predictor of ``trial_dir/model.pt`` on ``device`` (``cpu``, ``cuda``, ``auto``)."""
    import torch

    from posepipe.models.network import PoseNetwork
    from posepipe.training.devices import resolve_device
    from posepipe.training.loop import MODEL_FORMAT

    path = Path(trial_dir) / "model.pt"
    if not path.is_file():
        raise InputError("no model.pt here (not a finished train trial)", path=Path(trial_dir),
                         hint="pass runs/<name>/trial-<i> of a finished `posepipe train`")
    try:
        saved = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise InputError(f"cannot read the model: {exc.__class__.__name__}", path=path) from None
    if not isinstance(saved, dict) or saved.get("format") != MODEL_FORMAT:
        raise InputError("is not a posepipe train model", path=path)
    network = PoseNetwork(saved["config"])
    network.load_state_dict(saved["state_dict"])
    dev = resolve_device(device)
    return Predictor(network.to(dev), dev)


# --------------------------------------------------------------------------- batched prediction
# Works with any predictor with ``.image_size``, ``.convention`` and ``.predict(images, classes,
# batch_size)`` (a :class:`Predictor`, or the fakes of the tests).

def resize_to(images: np.ndarray, size: int) -> np.ndarray:
    """``images`` (N, H, W, 3) resized to (N, size, size, 3) with OpenCV (area when shrinking)."""
    import cv2

    if images.shape[1] == size and images.shape[2] == size:
        return images
    interp = cv2.INTER_AREA if images.shape[1] > size else cv2.INTER_LINEAR
    return np.stack([cv2.resize(im, (size, size), interpolation=interp) for im in images])


def predict_both(predictor, images: np.ndarray, classes: list[str], batch_size: int) -> dict:
    """Predict ``images`` and give the rotations in both conventions.

    Returns :func:`posepipe.geometry.so3.rotations_in_both` of the predictor's rotations
    (``rotation`` camera, ``rotation_paper``, ``azimuth``, ``elevation``, ``theta`` degrees)
    plus ``probabilities`` (N, K) float32 or None.

    Convention: the predictor's output is in ``predictor.convention`` (camera or paper) and
        converted through the angles.
    """
    from posepipe.geometry.so3 import rotations_in_both

    out = predictor.predict(resize_to(images, int(predictor.image_size)), classes, batch_size=batch_size)
    rotation = np.asarray(out["rotation"], dtype=np.float64)
    if rotation.shape != (len(images), 3, 3):
        raise InputError(f"predictor returned rotations of shape {rotation.shape} for {len(images)} images")
    result = rotations_in_both(rotation, predictor.convention)
    probs = out.get("probabilities")
    result["probabilities"] = None if probs is None else np.asarray(probs, dtype=np.float32)
    return result


class TrialPredictions:
    """Per-trial predicted rotations, angles and probabilities for N rows (NaN until filled)."""

    def __init__(self, n: int):
        self.data = {f"rotation{convention_suffix(c)}": np.full((n, 3, 3), np.nan) for c in CONVENTIONS}
        self.data.update({k: np.full(n, np.nan) for k in ANGLE_KEYS})
        self.probabilities = None
        self.n = n

    def put(self, idx: np.ndarray, pred: dict) -> None:
        for key in self.data:
            self.data[key][idx] = pred[key]
        probs = pred.get("probabilities")
        if probs is not None:
            if self.probabilities is None:
                self.probabilities = np.full((self.n, probs.shape[1]), np.nan, dtype=np.float32)
            self.probabilities[idx] = probs


def predict_all(predictors, batches, batch_size: int, n: int) -> list[TrialPredictions]:
    """Fill one :class:`TrialPredictions` of ``n`` rows per predictor.

    ``batches`` yields ``(idx, images, classes)``: the rows ``idx`` of the output, their uint8
    images (k, S, S, 3) and class names; every predictor predicts every batch.
    """
    buffers = [TrialPredictions(n) for _ in predictors]
    for idx, images, classes in batches:
        for predictor, buf in zip(predictors, buffers):
            buf.put(idx, predict_both(predictor, images, classes, batch_size))
    return buffers
