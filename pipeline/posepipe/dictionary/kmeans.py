"""Pose dictionaries: K-Means key poses, hard and soft labels, Bin & Delta targets.

Used by the ``dictionary`` stage and by the training code (which may relabel targets with
:func:`assign` / :func:`soft_labels` against the stored ``centers``).

Convention: targets ``y*`` and key poses ``z_k`` are in a representation ``repr``:
    ``"axis-angle"``: (N, 3), axis-angle (posepipe.geometry; the exponential map gives the
    rotation); ``"quaternion"``: (N, 4), quaternion order (posepipe.geometry), unit, on the
    canonical hemisphere ``w >= 0`` (:func:`posepipe.geometry.so3.canonical_quat`) before
    clustering; centres renormalised.
Convention: column vectors (posepipe.geometry), object-to-camera in whichever of camera or
    paper (posepipe.geometry) the caller's targets are in; nothing here depends on it.
Convention: geodesic angles are radians inside this module; :func:`quantization_error_deg`
    and everything named ``*_deg`` is in degrees.

Two clustering metrics:

- ``"euclidean"`` (the paper): scikit-learn ``KMeans`` (``MiniBatchKMeans`` above a size) on the
  targets as vectors of R^3 / R^4, i.e. clustering in the tangent space at the identity
  (axis-angle) or in the embedding R^4 (quaternions). Distance ``d(y, z) = ||y - z||``.
- ``"geodesic"``: Lloyd iterations on SO(3): assignment by geodesic angle, centre = chordal L2
  mean of the members projected back onto SO(3) (:func:`posepipe.geometry.so3.rotmat_mean`; we use
  the same SVD projection of the member sum, :func:`posepipe.geometry.so3.project_to_so3`, which is
  equal because the projection is scale invariant). Seeded k-means++ initialisation in the
  chordal embedding (rotation matrices as vectors of R^9). Every step lowers the chordal cost
  ``sum ||R_i - Z_{l_i}||_F^2`` (``= 8 sin^2(theta / 2)``, increasing in the geodesic angle
  theta), so it converges. Distance ``d(y, z) = theta(R(y), R(z))``.

The metric also defines the distance used by the soft labels and by :func:`default_gamma`
(Euclidean: the paper's formula; geodesic: the same formula with geodesic angles).

Determinism: every random choice comes from the ``seed`` argument; BLAS/OpenMP thread pools
are limited to one thread during fits because scikit-learn's K-Means reduces partial sums
per thread (results then differ in the last bit between machines with different core counts).
"""

from __future__ import annotations

import csv
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.distance import cdist
from scipy.special import softmax

from posepipe.core.errors import ComputeError, InputError, check_shape
from posepipe.geometry import so3 as geometry
from posepipe.names import REPRS

METRICS = ("euclidean", "geodesic")
# Rows per block in the N x K computations: bounded memory for millions of samples.
CHUNK = 16384
NEAR_COS = 0.99  # |cos(theta)| above this (theta < 8 or > 172 degrees): exact geodesic formula


def check_repr(repr: str) -> str:
    if repr not in REPRS:
        raise InputError(f"unknown representation {repr!r}; expected one of {', '.join(REPRS)}")
    return repr


def check_metric(metric: str) -> str:
    if metric not in METRICS:
        raise InputError(f"unknown dictionary metric {metric!r}; expected one of {', '.join(METRICS)}")
    return metric


def dimension(repr: str) -> int:
    """3 for axis-angle, 4 for quaternions."""
    return 3 if check_repr(repr) == "axis-angle" else 4


def _as_targets(values, repr: str, name: str = "targets") -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    check_shape(name, values, (dimension(repr),))
    return values


def canonical_targets(targets, repr: str) -> np.ndarray:
    """Targets ready for clustering: axis-angle unchanged (float64), quaternions unit and on
    the hemisphere ``w >= 0`` (q and -q are the same rotation).

    Convention: axis-angle, quaternion order (posepipe.geometry).
    """
    targets = _as_targets(targets, repr)
    if repr == "quaternion":
        return geometry.canonical_quat(targets)
    return targets.copy()


def targets_from_rotations(rotations, repr: str) -> np.ndarray:
    """Rotation matrices (N, 3, 3) to targets: axis-angle (angle in [0, pi]) or canonical quaternions."""
    if check_repr(repr) == "axis-angle":
        return geometry.rotmat_to_rotvec(rotations)
    return geometry.rotmat_to_quat(rotations)


def to_rotations(values, repr: str) -> np.ndarray:
    """Targets or centres (N, D) to rotation matrices (N, 3, 3).

    Convention: axis-angle (posepipe.geometry) through the exponential map (any norm, not only
    <= pi); quaternion order (posepipe.geometry), normalised first.
    """
    values = _as_targets(values, repr, "values")
    if repr == "axis-angle":
        return geometry.rotvec_to_rotmat(values)
    return geometry.quat_to_rotmat(values)


def key_rotations(centers, repr: str) -> np.ndarray:
    """The key rotations ``R(z_k)`` of a dictionary's centres, (K, 3, 3)."""
    return to_rotations(centers, repr)


# --------------------------------------------------------------------------- distances and labels

def _chunks(n: int, size: int = CHUNK):
    for start in range(0, n, size):
        yield slice(start, min(n, start + size))


def _flat(rotations) -> np.ndarray:
    return np.asarray(rotations, dtype=np.float64).reshape(-1, 9)


def distances(targets, centers, repr: str, metric: str = "euclidean") -> np.ndarray:
    """Distances (N, K) between targets and centres: ``||y - z||`` (euclidean, in the
    representation's coordinates) or the geodesic angle in radians (geodesic)."""
    targets = _as_targets(targets, repr)
    centers = _as_targets(centers, repr, "centers")
    if check_metric(metric) == "euclidean":
        return cdist(targets, centers)
    ra = _flat(to_rotations(targets, repr))
    rb = _flat(to_rotations(centers, repr))
    out = np.empty((len(ra), len(rb)))
    for rows in _chunks(len(ra)):
        # tr(A^T B) = 1 + 2 cos(theta) as one matrix product; arccos loses accuracy near 0 and pi
        # (about 1e-8 rad), so those pairs are recomputed with the atan2 form of the geometry module
        cos = np.clip((ra[rows] @ rb.T - 1.0) / 2.0, -1.0, 1.0)
        block = np.arccos(cos)
        i, j = np.nonzero(np.abs(cos) > NEAR_COS)
        if len(i):
            block[i, j] = geometry.rotmat_geodesic_distance(ra[rows][i].reshape(-1, 3, 3), rb[j].reshape(-1, 3, 3))
        out[rows] = block
    return out


def _nearest_chordal(rotations_flat: np.ndarray, centers_flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Label and ``tr(R^T Z)`` of the nearest centre of each rotation (both as (N, 9) vectors).

    ``tr(R^T Z) = 1 + 2 cos(theta)`` decreases with the geodesic angle theta, so its argmax is
    the geodesic nearest centre (first one on ties, like :func:`numpy.argmin`).
    """
    labels = np.empty(len(rotations_flat), dtype=np.int64)
    best = np.empty(len(rotations_flat))
    for rows in _chunks(len(rotations_flat)):
        dots = rotations_flat[rows] @ centers_flat.T
        labels[rows] = np.argmax(dots, axis=1)
        best[rows] = dots[np.arange(len(dots)), labels[rows]]
    return labels, best


def assign(targets, centers, repr: str = "axis-angle", metric: str = "euclidean") -> np.ndarray:
    """Hard labels ``l* = argmin_k d(y*, z_k)``, (N,) int64 (first centre on ties).

    Euclidean: ``d = ||y* - z_k||`` on the targets as given (quaternions: call
    :func:`canonical_targets` first, as the stage does). Geodesic: ``d`` is the geodesic angle
    between ``R(y*)`` and ``R(z_k)``, independent of the quaternion sign.
    """
    targets = _as_targets(targets, repr)
    centers = _as_targets(centers, repr, "centers")
    if check_metric(metric) == "geodesic":
        labels, _ = _nearest_chordal(_flat(to_rotations(targets, repr)), _flat(to_rotations(centers, repr)))
        return labels
    labels = np.empty(len(targets), dtype=np.int64)
    for rows in _chunks(len(targets)):
        labels[rows] = np.argmin(cdist(targets[rows], centers, "sqeuclidean"), axis=1)
    return labels


def default_gamma(centers, repr: str = "axis-angle", metric: str = "euclidean") -> float:
    """``gamma = 0.5 / min_{i != j} d(z_i, z_j)^2`` (the paper's soft-label temperature).

    Raises :class:`~posepipe.core.errors.ComputeError` when two centres coincide (gamma undefined).
    """
    centers = _as_targets(centers, repr, "centers")
    if len(centers) < 2:
        raise ComputeError("a dictionary needs at least 2 key poses to define gamma")
    d = distances(centers, centers, repr, metric)
    np.fill_diagonal(d, np.inf)
    closest = float(d.min())
    if not closest > 0.0:
        raise ComputeError("two key poses of the dictionary coincide, so gamma = 0.5 / min distance^2 is undefined",
                           hint="lower K or set gamma in the manifest")
    return 0.5 / closest ** 2


def soft_labels(targets, centers, gamma: float, repr: str = "axis-angle", metric: str = "euclidean",
                dtype=np.float64) -> np.ndarray:
    """``p*_k = exp(-gamma d(y*, z_k)^2) / sum_j exp(-gamma d(y*, z_j)^2)``, (N, K), rows sum to 1.

    Computed as a softmax (shifted by the row maximum, so no row underflows to 0/0).
    ``d`` as in :func:`distances`; with the defaults this is the paper's formula.
    """
    targets = _as_targets(targets, repr)
    centers = _as_targets(centers, repr, "centers")
    if not gamma > 0:
        raise InputError(f"gamma must be positive, got {gamma!r}")
    out = np.empty((len(targets), len(centers)), dtype=dtype)
    for rows in _chunks(len(targets)):
        d = distances(targets[rows], centers, repr, metric)
        out[rows] = softmax(-gamma * d * d, axis=1)
    return out


def simple_targets(targets, centers, labels, repr: str = "axis-angle", metric: str = "euclidean") -> np.ndarray:
    """The Simple Bin & Delta target ``y* - z_{l*}``, (N, D).

    With quaternions and the geodesic metric, ``y*`` is first put on the sign of ``z_{l*}``
    (``-y*`` is the same rotation, and the geodesic label may lie across the hemisphere
    boundary), so ``z_{l*} + target`` is ``+-y*``, always the rotation of ``y*``.
    """
    targets = _as_targets(targets, repr)
    centers = _as_targets(centers, repr, "centers")
    chosen = centers[np.asarray(labels, dtype=np.int64)]
    if repr == "quaternion" and metric == "geodesic":
        sign = np.where(np.sum(targets * chosen, axis=1) < 0, -1.0, 1.0)
        targets = targets * sign[:, None]
    return targets - chosen


def log_euclidean_targets(rotations, keys, labels) -> np.ndarray:
    """The Log-Euclidean target ``log(R_{l*}^T R*)``, (N, 3) axis-angle radians (angle in [0, pi]).

    ``rotations``: R* (N, 3, 3); ``keys``: the key rotations (K, 3, 3) of :func:`key_rotations`.
    """
    rotations = np.asarray(rotations, dtype=np.float64)
    check_shape("rotations", rotations, (3, 3))
    chosen = np.asarray(keys, dtype=np.float64)[np.asarray(labels, dtype=np.int64)]
    return geometry.rotmat_to_rotvec(np.swapaxes(chosen, -1, -2) @ rotations)


def quantization_error_deg(rotations, keys, labels) -> np.ndarray:
    """Geodesic angle in degrees between each R* and its key rotation R_{l*}: the error of a
    perfect classifier. ``rotations`` (N, 3, 3), ``keys`` (K, 3, 3), ``labels`` (N,)."""
    chosen = np.asarray(keys, dtype=np.float64)[np.asarray(labels, dtype=np.int64)]
    return np.rad2deg(geometry.rotmat_geodesic_distance(rotations, chosen))


# --------------------------------------------------------------------------- clustering

@dataclass(frozen=True)
class KMeansSettings:
    """How to fit one dictionary. ``minibatch_above``: sample counts above this use
    ``MiniBatchKMeans`` (euclidean) with ``batch_size``; ``max_iter`` / ``tol`` as in scikit-learn
    (geodesic: at most ``max_iter`` Lloyd steps, stopping when no label changes)."""

    n_init: int = 4
    max_iter: int = 300
    tol: float = 1e-4
    minibatch_above: int = 10_000_000  # above the Render-for-CNN set (2.4 M): full K-Means, the released code's
    batch_size: int = 4096


DISTINCT_DECIMALS = 8  # targets equal to this many decimals are one pose (float noise of conversions)


def distinct_count(targets, repr: str = "axis-angle", metric: str = "euclidean") -> int:
    """Number of distinct poses among the targets: the most centres K-Means can place.

    Euclidean: distinct target vectors; geodesic: distinct rotations (axis-angle ``r`` and
    ``-r`` at angle pi, or ``q`` and ``-q``, are one rotation). Values equal to
    :data:`DISTINCT_DECIMALS` decimals count once: the same pose reached through different
    Euler angles (gimbal lock) differs only by rounding.
    """
    targets = _as_targets(targets, repr)
    if check_metric(metric) == "geodesic":
        values = _flat(to_rotations(targets, repr))
    else:
        values = targets
    # + 0.0 turns -0.0 into 0.0 so that rounding does not split them
    return int(len(np.unique(np.round(values, DISTINCT_DECIMALS) + 0.0, axis=0)))


def _one_thread():
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1)


def _sub_seed(seed: int, *path: int) -> int:
    """A 32-bit seed derived from ``seed`` and a path of integers (no global RNG state)."""
    return int(np.random.SeedSequence([int(seed), *map(int, path)]).generate_state(1)[0])


def euclidean_kmeans(points, k: int, seed: int, settings: KMeansSettings = KMeansSettings()) -> np.ndarray:
    """K-Means centres (k, D) of ``points`` by scikit-learn (k-means++ init, seeded)."""
    from sklearn.cluster import KMeans, MiniBatchKMeans
    from sklearn.exceptions import ConvergenceWarning

    points = np.asarray(points, dtype=np.float64)
    with _one_thread(), warnings.catch_warnings():
        warnings.simplefilter("error", category=ConvergenceWarning)  # never silently fewer clusters
        if len(points) > settings.minibatch_above:
            model = MiniBatchKMeans(n_clusters=k, init="k-means++", n_init=settings.n_init, random_state=seed,
                                    batch_size=settings.batch_size, max_iter=settings.max_iter)
        else:
            model = KMeans(n_clusters=k, init="k-means++", n_init=settings.n_init, random_state=seed,
                           max_iter=settings.max_iter, tol=settings.tol, algorithm="lloyd")
        try:
            model.fit(points)
        except Warning as exc:
            raise ComputeError(f"K-Means with K = {k} on {len(points)} samples: {exc}") from None
    return np.asarray(model.cluster_centers_, dtype=np.float64)


def geodesic_kmeans(rotations, k: int, seed: int, settings: KMeansSettings = KMeansSettings()):
    """Geodesic K-Means on SO(3): returns ``(centres (k, 3, 3), labels (N,), chordal cost)``.

    Convention: rotation matrices in, key rotations out (same convention as the input).
    Each of ``settings.n_init`` runs starts from seeded k-means++ in the chordal embedding;
    the run of lowest chordal cost ``sum ||R_i - Z_{l_i}||_F^2`` is kept (the first on ties).
    An empty cluster is re-seeded with the sample farthest from its centre.
    """
    from sklearn.cluster import kmeans_plusplus

    flat = _flat(rotations)
    n = len(flat)
    if k > n:
        raise ComputeError(f"geodesic K-Means with K = {k} on only {n} samples")
    best = None
    for run in range(settings.n_init):
        with _one_thread():
            init, _ = kmeans_plusplus(flat, k, random_state=_sub_seed(seed, run))
        centers = _flat(geometry.project_to_so3(init.reshape(k, 3, 3)))
        previous = None
        for _ in range(max(1, settings.max_iter)):
            labels, dots = _nearest_chordal(flat, centers)
            if previous is not None and np.array_equal(labels, previous):
                break
            previous = labels
            counts = np.bincount(labels, minlength=k)
            sums = np.stack([np.bincount(labels, weights=flat[:, j], minlength=k) for j in range(9)], axis=1)
            empty = np.flatnonzero(counts == 0)
            if len(empty):
                # farthest samples first (stable order: deterministic)
                far = np.argsort(-(6.0 - 2.0 * dots), kind="stable")[: len(empty)]
                sums[empty] = flat[far]
            centers = _flat(geometry.project_to_so3(sums.reshape(k, 3, 3)))
        labels, dots = _nearest_chordal(flat, centers)
        cost = float(np.sum(np.maximum(6.0 - 2.0 * dots, 0.0)))
        if best is None or cost < best[2]:
            best = (centers.reshape(k, 3, 3).copy(), labels, cost)
    return best


def fit_centers(targets, k: int, repr: str, metric: str, seed: int,
                settings: KMeansSettings = KMeansSettings()) -> np.ndarray:
    """The dictionary's centres ``z_k`` (k, D) in ``repr``, fit on canonical ``targets``.

    Euclidean: scikit-learn K-Means on the vectors; quaternion centres are renormalised (and
    put on ``w >= 0``). Geodesic: :func:`geodesic_kmeans` on ``R(y*)``; centres are the key
    rotations' axis-angle (angle in [0, pi]) or canonical quaternions.
    """
    targets = canonical_targets(targets, repr)
    if check_metric(metric) == "euclidean":
        centers = euclidean_kmeans(targets, k, seed, settings)
        return canonical_targets(centers, repr) if repr == "quaternion" else centers
    keys, _, _ = geodesic_kmeans(to_rotations(targets, repr), k, seed, settings)
    return targets_from_rotations(keys, repr)


@dataclass(frozen=True)
class FloorResult:
    """One fitted dictionary's quantization floor: median (and mean) geodesic error in degrees
    of a perfect classifier on the fit samples, with the K actually used."""

    k: int
    floor_deg: float
    mean_deg: float
    centers: np.ndarray


def quantization_floor(targets, k: int, repr: str, metric: str, seed: int,
                       settings: KMeansSettings = KMeansSettings(), reduce_k: bool = True) -> FloorResult:
    """Fit a dictionary on ``targets`` and measure its quantization floor on them.

    With fewer distinct targets than ``k``: K becomes that count when ``reduce_k`` (the floor
    is then 0), else :class:`~posepipe.core.errors.InputError`.
    """
    targets = canonical_targets(targets, repr)
    distinct = distinct_count(targets, repr, metric)
    if distinct < k:
        if not reduce_k:
            raise InputError(f"{distinct} distinct poses, fewer than K = {k}")
        k = distinct
    centers = fit_centers(targets, k, repr, metric, seed, settings)
    labels = assign(targets, centers, repr, metric)
    errors = quantization_error_deg(to_rotations(targets, repr), key_rotations(centers, repr), labels)
    return FloorResult(k=k, floor_deg=float(np.median(errors)), mean_deg=float(np.mean(errors)), centers=centers)


# --------------------------------------------------------------------------- real pose labels

def read_pose_labels_csv(path) -> dict[str, np.ndarray]:
    """Read a ``pascal3d_{train,valid}[_easy].csv`` label file (VOC 2012 part of Pascal3D+).

    Its header names 12 columns but each row has 9 values: image path, bbox x1 y1 x2 y2
    (0-based), class index 0-11 (alphabetical, :data:`posepipe.pascal3d.layout.CLASSES`),
    azimuth, elevation, theta in whole degrees taken mod 360.
    Returns ``class`` (object array of names) and float64 ``azimuth``, ``elevation``, ``theta``
    (degrees, as stored; angles mod 360 give the same rotations).
    """
    from posepipe.pascal3d.layout import CLASSES

    path = Path(path)
    try:
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise InputError(f"cannot read the label file: {exc.strerror}", path=path) from None
    if len(rows) < 2:
        raise InputError("label file has no rows", path=path)
    classes, angles = [], []
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != 9:
            raise InputError(f"line {line} has {len(row)} values, expected 9", path=path)
        try:
            index = int(row[5])
            values = [float(v) for v in row[6:9]]
        except ValueError:
            raise InputError(f"line {line}: class index and angles must be numbers", path=path) from None
        if not 0 <= index < len(CLASSES):
            raise InputError(f"line {line}: class index {index} is not in 0..{len(CLASSES) - 1}", path=path)
        classes.append(CLASSES[index])
        angles.append(values)
    angles = np.asarray(angles, dtype=np.float64)
    return {"class": np.asarray(classes, dtype=object), "azimuth": angles[:, 0], "elevation": angles[:, 1],
            "theta": angles[:, 2]}
