"""Held-out error during training: the model's MedErr on a fixed sample of ``crops.h5`` every N steps.

The train stage's ``[monitor]`` table (``every`` steps, ``splits``, ``objects`` a split) makes
each trial measure, at its step 0, every ``every`` steps and at its last step, the error of the
current network on the crops of each split (all of them, or with ``objects`` > 0 at most that
many a class, a seeded sample, the same for every measurement and model of a seed; with all
crops the last test point is the evaluate stage's ground-truth-box MedErr, up to rounding and
precision: the monitor runs in the training's precision, the evaluate stage in fp32), and
records it in ``history.json``
(``monitor``: a list of ``{"step", "<split>": MedErr}``). The report draws these beside the
training-batch error (``step_train_errors_deg``): the convergence figure.

Convention: errors are geodesic distances in degrees between the predicted and the true rotation
    in the run's convention, camera or paper (posepipe.geometry; ``crops.h5``'s ``rotation`` /
    ``rotation_paper`` columns); MedErr is the mean over classes of the per-class median (the
    evaluate stage's headline number).

Only the val curve may choose anything (a step budget, a recipe); the test curve is shown, never
used to select. The measurement changes nothing in training: the network is run in eval mode
under ``torch.no_grad`` (BatchNorm statistics untouched, no random numbers drawn), so
``model.pt`` is the same with and without monitoring.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from posepipe.core.errors import InputError
from posepipe.geometry.so3 import rotmat_geodesic_distance

SPLITS = ("train", "val", "test")


class Monitor:
    """The sampled crops of each split, resized to the network's input, with their categories and
    true rotations; :meth:`errors` measures a network on them."""

    def __init__(self, path: Path | str, classes: list[str], convention: str, image_size: int,
                 splits: list[str], objects: int, seed: int):
        from posepipe.datasets import CropsDataset

        self.path = Path(path)
        self.splits = list(splits)
        # the crops through the public dataset (one loader): rotations in the run's convention,
        # categories in the run's class order (-1: a class the run does not know)
        crops = CropsDataset(self.path, target="rotation", convention=convention, classes=list(classes),
                             image_size=image_size)
        self.samples: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        for k, split in enumerate(self.splits):
            rows = crops.rows(split=split)
            if not len(rows):
                raise InputError(f"has no {split} crops of the trained classes (monitor.splits)", path=self.path,
                                 hint="set monitor.splits to splits present, or monitor.every = 0")
            if objects > 0:  # at most `objects` crops of each class, a seeded choice per class
                rng = np.random.default_rng([int(seed), k])
                of_class = {c: rows[crops.categories[rows] == c] for c in np.unique(crops.categories[rows])}
                rows = np.sort(np.concatenate([rng.choice(r, size=min(objects, len(r)), replace=False)
                                               for r in of_class.values()]))
            self.samples[split] = (crops.images(rows), crops.categories[rows],
                                   np.asarray(crops.targets[rows], dtype=np.float64))

    def errors(self, model, model_name: str, repr: str, autocast, memory_format, batch_size: int = 256) -> dict:
        """``{split: MedErr}`` (degrees) of ``model`` (a PoseNetwork) on the sampled crops."""
        import torch

        from posepipe.models.heads import GroupLayout
        from posepipe.models.losses import predict_rotmat

        was_training = model.training
        model.eval()
        device = next(model.parameters()).device
        out = {}
        try:
            with torch.no_grad():
                for split, (images, category, true) in self.samples.items():
                    angles = np.empty(len(images))
                    for start in range(0, len(images), batch_size):
                        x = model.normalise(torch.from_numpy(images[start:start + batch_size]).to(device))
                        x = x.contiguous(memory_format=memory_format)
                        host = torch.from_numpy(category[start:start + batch_size])
                        cat = host.to(device)
                        with autocast():  # the layout from the categories on the host (no wait for the GPU)
                            outputs = model(x, cat, GroupLayout(host, model.head.categories, device))
                        out64 = {key: v.double() for key, v in outputs.items()}
                        centers = model.centers[cat].double() if model.centers.shape[1] else None
                        pred = predict_rotmat(model_name, repr, out64, centers).cpu().numpy()
                        angles[start:start + len(pred)] = np.degrees(
                            rotmat_geodesic_distance(pred, true[start:start + len(pred)]))
                    out[split] = class_mean_median(angles, category)
        finally:
            model.train(was_training)
        return out


def class_mean_median(angles: np.ndarray, category: np.ndarray) -> float:
    """Mean over the categories present of the median of ``angles``."""
    return float(np.mean([np.median(angles[category == c]) for c in np.unique(category)]))


def monitor_steps(every: int, steps: int, epochs: int) -> set[int]:
    """Global step counts (steps done, 0 = before the first) after which the monitor measures."""
    total = steps * epochs
    if every <= 0:
        return set()
    return set(range(0, total, every)) | {total}
