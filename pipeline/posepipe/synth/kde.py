"""Render-for-CNN's viewpoint and truncation distributions (its ``render_pipeline/kde/``).

Render-for-CNN estimates, per class, a kernel density of the real training objects' viewpoints
and one of their truncations, draws 10^6 samples of each into a file, and gives every rendered
image a line of each file picked at random. posepipe draws each image's view and truncation from
the same densities directly (:func:`sample_view`, :func:`sample_truncation`), with the image's
own generator: the same distributions, no pool of samples, and every image a function of its
seed alone.

The view density (``sample_viewpoints.m``): Gaussian product kernels at every object's
(azimuth, elevation, theta, distance / 3) (objects with distance 0 left out), bandwidth in each
dimension ``1.06 * std * n^(-1/5)`` (Silverman's one-dimensional rule applied per dimension,
``std`` with n - 1). A sample is then: azimuth mod 360; elevation and theta wrapped to
[-90, 90) by ``mod(x + 90, 180) - 90``; a distance outside [1, 29] replaced by the distance of
another sample within that range plus U(0, 1); and a share ``outlier_ratio`` (0.2) of the samples
get azimuth U(0, 360), elevation N(mean, 20) clipped to +-85 and theta N(mean, 20) clipped to
+-45, the means over every class's objects. The renderer uses ``max(0.01, distance)``
(``render_helper.py``).

The truncation densities (``get_voc12train_truncation_stats.m``, ``sample_truncations.m``): per
object, its ground-truth box against the box of its CAD model projected with its viewpoint,
``(gt - cad) / (cad width, cad height)`` for the left, top, right and bottom sides; two 2-D
densities, (left, right) and (top, bottom), with the same bandwidth rule. A sampled pair whose
``right - left`` (``bottom - top``) exceeds 1 is replaced by N(0, 0.1) clipped to +-0.5 for both;
a share ``outlier_ratio`` of the samples get all four sides N(0, 0.1) clipped to +-0.5.

The kernels are sampled with scikit-learn's :class:`~sklearn.neighbors.KernelDensity` (a
Gaussian kernel of bandwidth 1 over the points divided by their per-dimension bandwidths: the
product kernel of Render-for-CNN's MATLAB ``kde(points, bandwidth)``), seeded from the image's
generator.

Convention: degrees; Pascal3D+ viewpoint angles (azimuth 0 sees the front), theta as the
    annotations store it (Render-for-CNN's file names carry ``(-theta) mod 360``); distances in
    CAD units divided by 3 as Render-for-CNN does ("estimated distances from pascal3d
    annotations are over-estimated"); truncation fractions of the silhouette box, positive to
    the right / downwards (a positive left fraction cuts into the object).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from posepipe.core.errors import InputError
from posepipe.geometry.camera import Viewpoint, project_points
from posepipe.io import contracts as C
from posepipe.io.h5 import read_strings
from posepipe.shapenet import View
from posepipe.synth.objectnet3d import drawn_as
from posepipe.synth.scene import pose_prior, sample_pose

# sample_viewpoints.m / sample_truncations.m / run_sampling.m
DISTANCE_SCALE = 3.0          # distances / 3
DISTANCE_RANGE = (1.0, 29.0)  # distances outside are replaced
OUTLIER_ELEVATION_STD = 20.0
OUTLIER_ELEVATION_LIMIT = 85.0
OUTLIER_THETA_STD = 20.0
OUTLIER_THETA_LIMIT = 45.0
TRUNCATION_STD = 0.1          # the replacement / outlier truncations: N(0, 0.1) clipped to +-0.5
TRUNCATION_LIMIT = 0.5
MIN_DISTANCE = 0.01           # render_helper.py: max(0.01, distance)
MAX_REDRAWS = 1000            # draws of a distance within DISTANCE_RANGE before giving up


def bandwidth(points: np.ndarray, rule: str | float) -> np.ndarray:
    """Per-dimension kernel standard deviations of ``points`` (n, d).

    ``"render-for-cnn"``: ``1.06 * std * n^(-1/5)`` (what ``sample_viewpoints.m`` and
    ``sample_truncations.m`` pass to ``kde``); ``"scott"``: ``std * n^(-1/(d + 4))``, the MATLAB
    kde package's rule of thumb (``ksize(p, 'rot')``, with std rather than its robust IQR
    estimate) and the factor of scipy's ``gaussian_kde``; a number ``h``: ``h * std``.
    ``std`` with n - 1, as MATLAB's.
    """
    n, d = points.shape
    std = points.std(axis=0, ddof=1) if n > 1 else np.zeros(d)
    if rule == "render-for-cnn":
        return 1.06 * std * n ** (-0.2)
    if rule == "scott":
        return std * n ** (-1.0 / (d + 4))
    if isinstance(rule, (int, float)) and not isinstance(rule, bool):
        return float(rule) * std
    raise InputError(f"bandwidth must be \"render-for-cnn\", \"scott\" or a number, got {rule!r}")


@dataclass(frozen=True)
class Kernels:
    """A Gaussian product-kernel density: centres (n, d) and per-dimension bandwidths (d,)."""

    points: np.ndarray
    widths: np.ndarray

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        """One sample (d,): a centre at random plus Gaussian noise of the bandwidths."""
        # points / widths under one kernel of bandwidth 1 is the product kernel of the widths; a
        # dimension of width 0 (every point the same) is scaled by 1 and set back to that value
        tight = self.widths <= 0
        scale = np.where(tight, 1.0, self.widths)
        state = np.random.RandomState(int(rng.integers(0, 2**32)))
        out = _fitted(self, scale).sample(1, random_state=state)[0] * scale
        out[tight] = self.points[0, tight]
        return out


_FITTED: dict[int, tuple[Kernels, object]] = {}


def _fitted(kernels: Kernels, scale: np.ndarray):
    """The fitted :class:`~sklearn.neighbors.KernelDensity` of ``kernels`` (fitted once a process
    for the kernels of a work item; the entry keeps the kernels alive, so its id is not reused)."""
    from sklearn.neighbors import KernelDensity

    entry = _FITTED.get(id(kernels))
    if entry is None or entry[0] is not kernels:
        if len(_FITTED) > 64:
            _FITTED.clear()
        entry = (kernels, KernelDensity(kernel="gaussian", bandwidth=1.0).fit(kernels.points / scale))
        _FITTED[id(kernels)] = entry
    return entry[1]


def _kernels(points: np.ndarray, rule: str | float) -> Kernels:
    points = np.ascontiguousarray(points, dtype=np.float64)
    return Kernels(points, bandwidth(points, rule))


@dataclass(frozen=True)
class ClassDistribution:
    """Where one class's views and truncations come from.

    ``views``: kernels over (azimuth, elevation, theta, distance / 3), or None for the built-in
    prior (:func:`posepipe.synth.scene.sample_pose`, distance U(``prior_distance``)).
    ``truncations``: kernels over (left, right) and (top, bottom), or None (every truncation from
    N(0, 0.1) clipped to +-0.5, Render-for-CNN's law for its outliers). ``elevation_mean`` /
    ``theta_mean``: of the outliers. ``objects``: the counts the densities were estimated from.
    """

    cls: str
    views: Kernels | None
    truncations: tuple[Kernels, Kernels] | None
    elevation_mean: float
    theta_mean: float
    outlier_ratio: float
    prior_distance: tuple[float, float] = (1.0, 3.0)
    objects: dict[str, int] = field(default_factory=dict)

    @property
    def source(self) -> str:
        return "prior" if self.views is None else "annotations"

    def facts(self) -> dict:
        """What synth.json records about the class's densities."""
        out: dict = {"views": self.source, "objects": dict(self.objects),
                     "truncations": "prior" if self.truncations is None else "annotations"}
        if self.views is not None:
            out["view_bandwidth"] = [round(float(w), 6) for w in self.views.widths]
        if self.truncations is not None:
            out["truncation_bandwidth"] = [round(float(w), 6) for k in self.truncations for w in k.widths]
        return out


def wrap_90(x: float) -> float:
    """``mod(x + 90, 180) - 90``: [-90, 90)."""
    return float(np.mod(x + 90.0, 180.0) - 90.0)


def _kernel_view(dist: ClassDistribution, rng: np.random.Generator) -> np.ndarray:
    assert dist.views is not None
    sample = dist.views.draw(rng)
    low, high = DISTANCE_RANGE
    if not low <= sample[3] <= high:  # another sample's distance within range, plus U(0, 1)
        for _ in range(MAX_REDRAWS):
            other = dist.views.draw(rng)[3]
            if low <= other <= high:
                sample[3] = other + rng.uniform()
                break
        else:
            raise InputError(f"{dist.cls}: the annotated distances / 3 are almost never within "
                             f"[{low:g}, {high:g}]; check the annotations' distances")
    return sample


def _prior_view(dist: ClassDistribution, rng: np.random.Generator) -> np.ndarray:
    azimuth, elevation, theta = sample_pose(rng, drawn_as(dist.cls))  # a stand-in class: its model's prior
    return np.array([azimuth, elevation, theta, rng.uniform(*dist.prior_distance)])


def sample_view(dist: ClassDistribution, rng: np.random.Generator) -> View:
    """One view of the class (see the module docstring), distance at least 0.01."""
    sample = _kernel_view(dist, rng) if dist.views is not None else _prior_view(dist, rng)
    azimuth, elevation, theta = float(np.mod(sample[0], 360.0)), wrap_90(sample[1]), wrap_90(sample[2])
    if rng.uniform() < dist.outlier_ratio:
        azimuth = float(rng.uniform() * 360.0)
        elevation = float(np.clip(rng.normal(dist.elevation_mean, OUTLIER_ELEVATION_STD), -OUTLIER_ELEVATION_LIMIT,
                                  OUTLIER_ELEVATION_LIMIT))
        theta = float(np.clip(rng.normal(dist.theta_mean, OUTLIER_THETA_STD), -OUTLIER_THETA_LIMIT,
                              OUTLIER_THETA_LIMIT))
    return View(azimuth, elevation, theta, max(MIN_DISTANCE, float(sample[3])))


def _plain_truncations(rng: np.random.Generator, count: int) -> np.ndarray:
    return np.clip(rng.normal(0.0, TRUNCATION_STD, size=count), -TRUNCATION_LIMIT, TRUNCATION_LIMIT)


def sample_truncation(dist: ClassDistribution, rng: np.random.Generator) -> tuple[float, float, float, float]:
    """One truncation ``(left, right, top, bottom)`` of the class (see the module docstring)."""
    if dist.truncations is None:
        values = _plain_truncations(rng, 4)
    else:
        pairs = []
        for kernels in dist.truncations:
            pair = kernels.draw(rng)
            if pair[1] - pair[0] > 1.0:  # too truncated
                pair = _plain_truncations(rng, 2)
            pairs.append(pair)
        values = np.concatenate(pairs)
        if rng.uniform() < dist.outlier_ratio:
            values = _plain_truncations(rng, 4)
    left, right, top, bottom = (float(v) for v in values)
    return left, right, top, bottom


# --------------------------------------------------------------------------- the real annotations

@dataclass(frozen=True)
class AnnotationStatistics:
    """What the densities are estimated from, per class: ``views`` (n, 4) azimuth, elevation,
    theta, distance (distance 0 kept: the view density leaves those out), ``truncations`` (m, 4)
    left, right, top, bottom."""

    views: dict[str, np.ndarray]
    truncations: dict[str, np.ndarray]


def _cad_vertices(fh, cls: str, cad_index: int, cache: dict) -> np.ndarray | None:
    key = (cls, cad_index)
    if key not in cache:
        node = fh.get(f"cad/{cls}/{cad_index}/vertices")
        cache[key] = None if node is None else np.asarray(node[()], dtype=np.float64)
    return cache[key]


def _truncation(vertices: np.ndarray, row: dict) -> np.ndarray | None:
    """``(gt - cad) / (w, w, h, h)`` for left, right, top, bottom, or None when the CAD model
    cannot be projected (behind the camera, a degenerate box)."""
    vp = Viewpoint(row["azimuth"], row["elevation"], row["theta"], row["distance"], row["focal"], row["viewport"],
                   row["px"], row["py"])
    try:
        uv = project_points(vertices, vp)
    except InputError:
        return None
    x1, y1 = uv.min(axis=0)
    x2, y2 = uv.max(axis=0)
    width, height = x2 - x1, y2 - y1
    if not (np.isfinite(width) and np.isfinite(height)) or width <= 0 or height <= 0:
        return None
    gx1, gy1, gx2, gy2 = row["bbox"]
    return np.array([(gx1 - x1) / width, (gx2 - x2) / width, (gy1 - y1) / height, (gy2 - y2) / height])


OBJECT_COLUMNS = ("class", "split", "has_viewpoint", "azimuth", "elevation", "theta", "distance", "focal",
                  "viewport", "px", "py", "bbox", "cad_index")


def read_statistics(path: Path, splits: tuple[str, ...]) -> AnnotationStatistics:
    """The views and truncations of the objects of ``splits`` in ``annotations.h5`` (every class
    it has). Views: objects with a viewpoint; truncations: those with a viewpoint, a distance,
    a CAD model the file holds and a projection in front of the camera."""
    with C.open_input(path, "annotations", require=tuple(f"objects/{c}" for c in OBJECT_COLUMNS)) as fh:
        g = fh["objects"]
        classes = read_strings(g["class"])
        split = read_strings(g["split"])
        cols = {c: g[c][()] for c in OBJECT_COLUMNS if c not in ("class", "split")}
        views: dict[str, list] = {}
        truncations: dict[str, list] = {}
        cache: dict = {}
        for i, cls in enumerate(classes):
            row = {c: v[i] for c, v in cols.items()}
            angles = np.array([row["azimuth"], row["elevation"], row["theta"], row["distance"]], dtype=np.float64)
            if split[i] not in splits or not row["has_viewpoint"] or not np.all(np.isfinite(angles)):
                continue
            views.setdefault(cls, []).append(angles)
            if row["distance"] <= 0 or row["cad_index"] < 1:
                continue
            vertices = _cad_vertices(fh, cls, int(row["cad_index"]), cache)
            cut = None if vertices is None else _truncation(vertices, row)
            if cut is not None:
                truncations.setdefault(cls, []).append(cut)
    return AnnotationStatistics({c: np.array(v) for c, v in views.items()},
                                {c: np.array(v) for c, v in truncations.items()})


@dataclass(frozen=True)
class DensitySettings:
    """The manifest's keys of the densities: ``bandwidth`` (see :func:`bandwidth`),
    ``outlier_ratio``, ``min_objects`` (a class with fewer usable objects uses the prior),
    ``prior_distance`` (the prior's distance range)."""

    bandwidth: str | float = "render-for-cnn"
    outlier_ratio: float = 0.2
    min_objects: int = 10
    prior_distance: tuple[float, float] = (1.0, 3.0)


def class_distributions(classes: list[str], stats: AnnotationStatistics | None,
                        settings: DensitySettings) -> dict[str, ClassDistribution]:
    """Each class's :class:`ClassDistribution`: from ``stats`` (the real annotations) where a
    class has at least ``min_objects`` usable objects, else the built-in prior."""
    if stats is not None and stats.views:
        every = np.concatenate(list(stats.views.values()))
        elevation_mean, theta_mean = float(every[:, 1].mean()), float(every[:, 2].mean())
    else:  # the prior's classes: mean elevation of the classes, theta centred on 0
        prior = pose_prior()["classes"]
        elevation_mean, theta_mean = float(np.mean([p["elevation_mean"] for p in prior.values()])), 0.0
    out = {}
    for cls in classes:
        views = truncations = None
        counts = {"views": 0, "truncations": 0}
        if stats is not None:
            found = stats.views.get(cls, np.zeros((0, 4)))
            usable = found[found[:, 3] != 0]
            counts["views"] = len(usable)
            if len(usable) >= settings.min_objects:
                views = _kernels(usable * [1.0, 1.0, 1.0, 1.0 / DISTANCE_SCALE], settings.bandwidth)
            cuts = stats.truncations.get(cls, np.zeros((0, 4)))
            counts["truncations"] = len(cuts)
            if len(cuts) >= settings.min_objects:
                truncations = (_kernels(cuts[:, :2], settings.bandwidth), _kernels(cuts[:, 2:], settings.bandwidth))
        out[cls] = ClassDistribution(cls, views, truncations, elevation_mean, theta_mean, settings.outlier_ratio,
                                     settings.prior_distance, counts)
    return out
