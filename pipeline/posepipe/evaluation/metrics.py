"""Pose metrics of the reference paper: geodesic errors, MedErr and Acc_pi/6, per class and over trials.

Convention: column vectors (posepipe.geometry), object to camera; errors are geodesic
    angles ``arccos((tr(A^T B) - 1) / 2)`` reported in degrees, in [0, 180]: the rotation angle
    of ``A^T B``, which is ``||logm(A^T B)||_F / sqrt(2)`` (the Frobenius norm).
Convention: the ``spectral-norm`` evaluator (:data:`ERRORS`, only on request) is
    ``||logm(A^T B)||_2 / sqrt(2)`` (the spectral norm, MATLAB's default ``norm`` of a matrix),
    as Render-for-CNN's ``compute_vp_acc_mederror.m`` computes it: the spectral norm of the log of
    a rotation by theta is theta (its singular values are theta, theta, 0), so this is the
    geodesic angle divided by sqrt(2); its MedErr is sqrt(2) times too small and its Acc_pi/6
    counts errors under 30 sqrt(2) = 42.4 degrees.
Convention: camera and paper (posepipe.geometry), from the same Pascal3D+ angles (degrees).
Convention: ``MedErr`` is the median error of a class (degrees); ``Acc_pi/6`` the fraction of
    its objects with error strictly under 30 degrees (pi/6), as the paper and the toolkits
    (``R_angle < pi/6``). The mean over classes is the mean of the per-class values (the
    paper's "mean" column), not the median over all objects.
Convention: the standard deviation over trials is the sample standard deviation (ddof = 1);
    with one trial it is None.
Convention: a MedErr's standard error is that of its sampling of test objects: the standard
    deviation (ddof = 1) of the statistic over bootstrap resamples of the objects, drawn with
    replacement within each class (the classes keep their sizes), the same draws for every
    trial; the statistic is the mean over trials of the mean over classes of the per-class
    median. Two models evaluated on the same objects are compared with the same draws (a
    paired bootstrap), so what they share (the hard objects) cancels out of the difference.

Everything here is pure NumPy on arrays; the stages do the file work.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from posepipe.core.errors import InputError
from posepipe.geometry.so3 import rotmat_geodesic_distance
from posepipe.pascal3d.layout import class_order as dataset_order

ACC_THRESHOLD_DEG = 30.0
MEDERR = "MedErr"
ACC = "Acc_pi/6"
METRICS = (MEDERR, ACC)
# Which way is better, for bold-facing the best value of a table.
LOWER_IS_BETTER = {MEDERR: True, ACC: False}


GEODESIC = "geodesic"
SPECTRAL_NORM = "spectral-norm"
# The error measures ``posepipe evaluate --error`` offers: the geodesic angle (the default, the
# truth) and Render-for-CNN's spectral-norm variant, only to compare with numbers measured by it.
ERRORS = (GEODESIC, SPECTRAL_NORM)


def rotation_errors_deg(predicted, true, error: str = GEODESIC) -> np.ndarray:
    """Angle between predicted and true rotations (..., 3, 3), in degrees, by the evaluator
    ``error`` (:data:`ERRORS`; the conventions above).

    Convention: degrees in [0, 180] (``spectral-norm``: [0, 180 / sqrt(2)]); the same rotation
    convention must be used for both arguments.
    """
    geodesic = np.rad2deg(rotmat_geodesic_distance(predicted, true))
    if error == GEODESIC:
        return geodesic
    if error == SPECTRAL_NORM:
        return geodesic / math.sqrt(2.0)
    raise InputError(f"unknown error measure {error!r}", hint=f"one of {', '.join(ERRORS)}")


def summarize_errors(errors) -> dict:
    """``{"MedErr": median degrees, "Acc_pi/6": fraction < 30 degrees, "n": count}`` of an error list.

    NaN errors (no prediction) count as failures for Acc and as +inf for the median, so a
    missing prediction never improves a score. An empty list gives None values.
    """
    e = np.asarray(errors, dtype=np.float64).ravel()
    if e.size == 0:
        return {MEDERR: None, ACC: None, "n": 0}
    e = np.where(np.isnan(e), np.inf, e)
    med = float(np.median(e))
    return {MEDERR: med if math.isfinite(med) else None,
            ACC: float(np.mean(e < ACC_THRESHOLD_DEG)), "n": int(e.size)}


def class_metrics(errors, classes: Sequence[str], class_order: Iterable[str] | None = None) -> dict:
    """Per-class MedErr and Acc_pi/6 and their mean over the classes present.

    ``errors`` (N,) degrees, ``classes`` (N,) class names. Returns ``{"per_class": {cls: summary},
    "mean": {"MedErr", "Acc_pi/6"}, "classes": [classes with objects]}``; ``mean`` averages the
    per-class values over the classes that have objects (all 12 in the paper's protocol).
    ``class_order``: the data set's class list (a class outside it is an error); default: the
    classes of ``classes`` in the data set's order (:func:`posepipe.pascal3d.layout.class_order`).
    """
    errors = np.asarray(errors, dtype=np.float64).ravel()
    classes = np.asarray(list(classes), dtype=object)
    if classes.shape != errors.shape:
        raise InputError(f"{errors.size} errors but {classes.size} class names")
    known = list(class_order) if class_order is not None else dataset_order(classes.tolist())
    unknown = sorted(set(classes.tolist()) - set(known))
    if unknown:
        raise InputError(f"unknown class names {unknown}", hint=f"classes: {', '.join(known)}")
    per_class = {}
    for cls in known:
        mask = classes == cls
        if mask.any():
            per_class[cls] = summarize_errors(errors[mask])
    mean = {}
    for metric in METRICS:
        values = [s[metric] for s in per_class.values()]
        mean[metric] = None if not values or any(v is None for v in values) else float(np.mean(values))
    return {"per_class": per_class, "mean": mean, "classes": list(per_class)}


def mean_std(values: Sequence[float | None]) -> dict:
    """``{"mean", "std", "trials"}`` of per-trial values; None values make the result None.

    Convention: sample standard deviation (ddof = 1); None for a single trial.
    """
    vals = list(values)
    if not vals or any(v is None for v in vals):
        return {"mean": None, "std": None, "trials": len(vals)}
    arr = np.asarray(vals, dtype=np.float64)
    return {"mean": float(arr.mean()), "std": float(arr.std(ddof=1)) if arr.size > 1 else None,
            "trials": int(arr.size)}


def aggregate_trials(trials: Sequence[dict], metrics: Sequence[str] = METRICS) -> dict:
    """Mean and standard deviation over trials of :func:`class_metrics`-shaped results.

    Returns ``{"per_class": {cls: {metric: {"mean", "std", "trials"}, "n": count}},
    "mean": {metric: {"mean", "std", "trials"}}}``. A class must be present in every trial.
    """
    if not trials:
        return {"per_class": {}, "mean": {}}
    classes = list(trials[0]["per_class"])
    per_class = {}
    for cls in classes:
        entry = {m: mean_std([t["per_class"].get(cls, {}).get(m) for t in trials]) for m in metrics}
        entry["n"] = trials[0]["per_class"][cls].get("n")
        per_class[cls] = entry
    mean = {m: mean_std([t["mean"].get(m) for t in trials]) for m in metrics}
    return {"per_class": per_class, "mean": mean}


BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0


def bootstrap_draws(classes: Sequence[str], n_resamples: int = BOOTSTRAP_RESAMPLES,
                    seed: int = BOOTSTRAP_SEED) -> list[np.ndarray]:
    """One (n_resamples, n_c) array of object indices a class (sorted class order), each row a
    resample with replacement of that class's objects: the stratified draws of the bootstrap
    (see the standard-error convention above). Seeded: the same classes give the same draws."""
    classes = np.asarray(list(classes), dtype=object)
    rng = np.random.default_rng(seed)
    draws = []
    for cls in sorted(set(classes.tolist())):
        members = np.flatnonzero(classes == cls)
        draws.append(members[rng.integers(0, len(members), size=(int(n_resamples), len(members)))])
    return draws


def mederr_replicates(errors, draws: list[np.ndarray]) -> np.ndarray:
    """The MedErr statistic (mean over trials of the mean over classes of the per-class median,
    degrees) of each resample of ``draws`` (:func:`bootstrap_draws`); ``errors`` (trials, N) or
    (N,) degrees. Returns (n_resamples,)."""
    errors = np.atleast_2d(np.asarray(errors, dtype=np.float64))
    errors = np.where(np.isnan(errors), np.inf, errors)  # a missing prediction never helps (summarize_errors)
    medians = [np.median(errors[:, idx], axis=-1) for idx in draws]  # each (trials, n_resamples)
    return np.mean(np.mean(medians, axis=0), axis=0)


def mederr_bootstrap(errors, classes: Sequence[str], n_resamples: int = BOOTSTRAP_RESAMPLES,
                     seed: int = BOOTSTRAP_SEED) -> tuple[float, np.ndarray | None]:
    """The MedErr statistic of the objects themselves (degrees) and its bootstrap replicates
    (:func:`mederr_replicates` over :func:`bootstrap_draws` of ``classes``), or None for the
    replicates when a class has fewer than two objects (nothing to resample). ``errors``
    (trials, N) or (N,) degrees of the objects ``classes`` (N,). The draws depend on the classes
    and the seed alone, so two models of the same objects have paired replicates: their
    difference is the replicate of the difference (:func:`mederr_difference`)."""
    errors = np.atleast_2d(np.asarray(errors, dtype=np.float64))
    classes = list(classes)
    labels = np.asarray(classes, dtype=object)
    rows_of_class = [np.flatnonzero(labels == c)[None, :] for c in sorted(set(classes))]
    statistic = float(mederr_replicates(errors, rows_of_class)[0])
    draws = bootstrap_draws(classes, n_resamples, seed)
    if not draws or min(d.shape[1] for d in draws) < 2:
        return statistic, None
    return statistic, mederr_replicates(errors, draws)


def replicates_standard_error(replicates: np.ndarray | None) -> float | None:
    """The standard deviation (ddof 1) of bootstrap replicates: the standard error; None without
    replicates or when one is not finite (a missing prediction)."""
    if replicates is None or not np.all(np.isfinite(replicates)):
        return None
    return float(np.std(replicates, ddof=1))


def mederr_standard_error(errors, classes: Sequence[str], n_resamples: int = BOOTSTRAP_RESAMPLES,
                          seed: int = BOOTSTRAP_SEED) -> float | None:
    """Bootstrap standard error (degrees) of a MedErr (the convention above); ``errors``
    (trials, N) or (N,) degrees of the objects ``classes`` (N,). None when a class has fewer
    than two objects (nothing to resample) or an error is missing."""
    return replicates_standard_error(mederr_bootstrap(errors, classes, n_resamples, seed)[1])


def mederr_difference(errors_a, errors_b, classes: Sequence[str], n_resamples: int = BOOTSTRAP_RESAMPLES,
                      seed: int = BOOTSTRAP_SEED) -> tuple[float, float | None]:
    """MedErr of b minus MedErr of a (degrees; positive: a is better) and the paired bootstrap
    standard error of that difference, for two models evaluated on the same objects
    ``classes`` (N,) in the same order (the convention above). The standard error is None as
    in :func:`mederr_standard_error`."""
    errors_a = np.atleast_2d(np.asarray(errors_a, dtype=np.float64))
    errors_b = np.atleast_2d(np.asarray(errors_b, dtype=np.float64))
    classes = list(classes)
    if errors_a.shape[-1] != len(classes) or errors_b.shape[-1] != len(classes):
        raise InputError(f"errors of {errors_a.shape[-1]} and {errors_b.shape[-1]} objects for {len(classes)} "
                         "class names: a paired difference needs the same objects")
    return paired_difference(*(mederr_bootstrap(e, classes, n_resamples, seed) for e in (errors_a, errors_b)))


def paired_difference(bootstrap_a: tuple[float, np.ndarray | None],
                      bootstrap_b: tuple[float, np.ndarray | None]) -> tuple[float, float | None]:
    """b's statistic minus a's and the standard error of that difference, from the
    :func:`mederr_bootstrap` of two models on the same objects (paired draws)."""
    (a, replicates_a), (b, replicates_b) = bootstrap_a, bootstrap_b
    if replicates_a is None or replicates_b is None:
        return b - a, None
    return b - a, replicates_standard_error(replicates_b - replicates_a)


def azimuth_bins(azimuth, k: int) -> np.ndarray:
    """Index of the azimuth bin, K bins of width 360/K centred on 0, 360/K, 2*360/K, ...,
    exactly as the toolkit's ``find_interval`` (VDPM ``compute_recall_precision_accuracy.m``).

    Convention: degrees (any real value, taken mod 360); ``w = 360/K``. The toolkit's edges are
    ``[0, w/2, w/2 + w, ..., 360 - w/2]``: bin i (0-based) covers ``[i*w - w/2, i*w + w/2)``,
    bin 0 straddles 0 (``[0, w/2)`` and only azimuths *strictly above* ``360 - w/2``), and the
    last bin K-1 is closed, ``[360 - 3w/2, 360 - w/2]``: an azimuth of exactly ``360 - w/2``
    (315 for K = 4, a multiple of 15 that real coarse records hold) is in bin K-1, not 0.
    The edges are computed as the toolkit's colon range, ``w/2 + j*w``. NaN azimuths give -1.
    """
    if int(k) < 1:
        raise InputError(f"number of azimuth bins must be at least 1, got {k}")
    k = int(k)
    a = np.mod(np.nan_to_num(np.asarray(azimuth, dtype=np.float64), nan=0.0), 360.0)
    width = 360.0 / k
    edges = np.concatenate([[0.0], width / 2.0 + np.arange(k) * width])  # K + 1 edges
    # find_interval: 1-based index of the first edge above a, minus 1 (K if none is above)
    ind = np.minimum(np.searchsorted(edges, a, side="right"), k)
    ind = np.where(a > edges[-1], 1, ind)
    bins = (ind - 1).astype(np.int64)
    return np.where(np.isnan(np.asarray(azimuth, dtype=np.float64)), -1, bins)
