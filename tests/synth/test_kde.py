"""posepipe.synth.kde: Render-for-CNN's view and truncation densities (its kde/), the statistics read
from annotations.h5, and the built-in prior."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from posepipe.core.errors import InputError
from posepipe.geometry.camera import Viewpoint, project_points
from posepipe.io.h5 import write_strings
from posepipe.synth.kde import (
    AnnotationStatistics,
    DensitySettings,
    Kernels,
    bandwidth,
    class_distributions,
    read_statistics,
    sample_truncation,
    sample_view,
    wrap_90,
)


def draws(fn, dist, n: int, seed: int = 0) -> np.ndarray:
    return np.array([tuple(vars(v).values()) if hasattr(v, "__dict__") else v
                     for v in (fn(dist, np.random.default_rng([seed, i])) for i in range(n))], dtype=np.float64)


def test_bandwidth_rules_by_hand():
    points = np.array([[0.0, 10.0], [2.0, 10.0], [4.0, 16.0], [6.0, 16.0]])
    std = np.array([np.sqrt(20.0 / 3.0), np.sqrt(12.0)])  # n - 1, as MATLAB's std
    np.testing.assert_allclose(bandwidth(points, "render-for-cnn"), 1.06 * std * 4 ** -0.2)
    np.testing.assert_allclose(bandwidth(points, "scott"), std * 4 ** (-1 / 6))
    np.testing.assert_allclose(bandwidth(points, 0.5), 0.5 * std)
    with pytest.raises(InputError, match="bandwidth"):
        bandwidth(points, "silverman")


def test_kernel_draws_are_a_centre_plus_the_bandwidths_noise():
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.normal(0, 1, 400), rng.normal(50, 5, 400)])
    kernels = Kernels(points, np.array([0.5, 3.0]))
    samples = np.array([kernels.draw(np.random.default_rng([2, i])) for i in range(4000)])
    assert np.all(np.abs(samples.mean(0) - points.mean(0)) < [0.06, 0.4])
    np.testing.assert_allclose(samples.std(0), np.sqrt(points.var(0) + [0.25, 9.0]), rtol=0.05)
    # seeded: the same generator draws the same sample
    a, b = kernels.draw(np.random.default_rng(7)), kernels.draw(np.random.default_rng(7))
    assert np.array_equal(a, b)


def test_a_dimension_of_width_zero_keeps_its_single_value():
    kernels = Kernels(np.array([[1.0, 3.0], [2.0, 3.0], [5.0, 3.0]]), np.array([0.3, 0.0]))
    assert {float(kernels.draw(np.random.default_rng(i))[1]) for i in range(50)} == {3.0}


def distribution(views: np.ndarray | None = None, truncations: np.ndarray | None = None, outliers: float = 0.2,
                 cls: str = "car", **settings):
    stats = None if views is None else AnnotationStatistics({cls: views}, {} if truncations is None
                                                            else {cls: truncations})
    return class_distributions([cls], stats, DensitySettings(outlier_ratio=outliers, **settings))[cls]


def annotated_views(n: int = 300, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.normal(90, 10, n), rng.normal(10, 4, n), rng.normal(0, 3, n), rng.uniform(4.5, 9, n)])


def test_views_are_wrapped_and_distances_kept_in_range_as_sample_viewpoints_m():
    views = annotated_views()
    views[:50, 1] = 100.0  # elevations past 90 wrap to [-90, 90)
    views[:30, 3] = 1.5    # distance / 3 = 0.5 < 1: replaced by another sample's distance + U(0, 1)
    dist = distribution(views, outliers=0.0)
    got = draws(sample_view, dist, 3000)
    assert got[:, 0].min() >= 0 and got[:, 0].max() < 360
    assert got[:, 1].min() >= -90 and got[:, 1].max() < 90 and (got[:, 1] < -60).mean() > 0.1
    assert got[:, 3].min() >= 1.0 and got[:, 3].max() <= 30.0  # [1, 29], a replaced one + U(0, 1)
    assert wrap_90(90.0) == -90.0 and wrap_90(-91.0) == 89.0


def test_the_outlier_share_gets_uniform_azimuths_and_gaussian_elevations():
    dist = distribution(annotated_views(), outliers=0.2)
    got = draws(sample_view, dist, 4000)
    far = np.abs((got[:, 0] - 90 + 180) % 360 - 180) > 60  # the density has almost nothing there
    expected = 0.2 * (1 - 120 / 360)
    assert abs(far.mean() - expected) < 0.02
    assert np.abs(got[:, 2]).max() <= 45.0 + 1e-9 and np.abs(got[:, 1]).max() < 90


def test_no_outliers_with_ratio_zero_and_distance_at_least_001():
    got = draws(sample_view, distribution(annotated_views(), outliers=0.0), 2000)
    assert (np.abs((got[:, 0] - 90 + 180) % 360 - 180) > 60).mean() < 0.002
    assert got[:, 3].min() >= 0.01


def test_too_few_objects_falls_back_to_the_prior():
    few = distribution(annotated_views(5), min_objects=10)
    assert few.source == "prior" and few.facts()["objects"]["views"] == 5
    got = draws(sample_view, few, 500)
    assert 1.0 <= got[:, 3].min() and got[:, 3].max() <= 3.0  # prior_distance
    assert distribution(annotated_views(20), min_objects=10).source == "annotations"


def test_truncations_follow_sample_truncations_m():
    rng = np.random.default_rng(3)
    cuts = np.column_stack([rng.normal(0.05, 0.02, 300), rng.normal(-0.05, 0.02, 300),
                            rng.normal(0.3, 0.02, 300), rng.normal(0.0, 0.02, 300)])
    dist = distribution(annotated_views(), cuts, outliers=0.0)
    got = draws(sample_truncation, dist, 2000)
    np.testing.assert_allclose(got.mean(0), [0.05, -0.05, 0.3, 0.0], atol=0.01)
    # a (left, right) pair with right - left > 1 ("too truncated") is replaced by N(0, 0.1) clipped to 0.5
    cuts[:, 0], cuts[:, 1] = -0.8, 0.8
    got = draws(sample_truncation, distribution(annotated_views(), cuts, outliers=0.0), 2000)
    assert np.abs(got[:, :2]).max() <= 0.5 and abs(got[:, 0].std() - 0.1) < 0.01
    # without truncation statistics: all four from N(0, 0.1) clipped to +-0.5
    got = draws(sample_truncation, distribution(annotated_views()), 2000)
    assert np.abs(got).max() <= 0.5 and np.all(np.abs(got.std(0) - 0.1) < 0.01)


def test_outlier_truncations_replace_all_four():
    rng = np.random.default_rng(4)
    cuts = np.column_stack([rng.normal(0.4, 0.001, 300)] * 4)
    got = draws(sample_truncation, distribution(annotated_views(), cuts, outliers=0.2), 4000)
    far = np.abs(got - 0.4) > 0.05
    assert abs(far.any(axis=1).mean() - 0.2) < 0.02
    assert (far.any(axis=1) & ~far.all(axis=1)).mean() < 0.001  # the four sides together (or by chance near 0.4)


# --------------------------------------------------------------------------- annotations.h5

def write_annotations(path, rows: list[dict], cad: dict) -> None:
    """An annotations.h5 with the columns read_statistics reads (docs/contracts.md)."""
    with h5py.File(path, "w") as fh:
        g = fh.create_group("objects")
        write_strings(g, "class", [r["class"] for r in rows])
        write_strings(g, "split", [r["split"] for r in rows])
        for name in ("azimuth", "elevation", "theta", "distance", "focal", "viewport", "px", "py"):
            g.create_dataset(name, data=np.array([r[name] for r in rows], dtype=np.float64))
        g.create_dataset("has_viewpoint", data=np.array([r["has_viewpoint"] for r in rows], dtype=bool))
        g.create_dataset("cad_index", data=np.array([r["cad_index"] for r in rows], dtype=np.int32))
        g.create_dataset("bbox", data=np.array([r["bbox"] for r in rows], dtype=np.float64))
        for (cls, index), vertices in cad.items():
            fh.create_dataset(f"cad/{cls}/{index}/vertices", data=vertices)


CUBE = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.3, 0.3) for z in (-0.2, 0.2)])


def object_row(az, split="train", **extra) -> dict:
    row = {"class": "car", "split": split, "azimuth": az, "elevation": 10.0, "theta": 2.0, "distance": 6.0,
           "focal": 1.0, "viewport": 3000.0, "px": 250.0, "py": 200.0, "has_viewpoint": True, "cad_index": 1}
    row.update(extra)
    if "bbox" not in row:
        vp = Viewpoint(row["azimuth"], row["elevation"], row["theta"], row["distance"], 1.0, 3000.0, 250.0, 200.0)
        uv = project_points(CUBE, vp)
        x1, y1, x2, y2 = (*uv.min(0), *uv.max(0))
        w, h = x2 - x1, y2 - y1
        # the annotated box: 10 % cut on the left, 20 % on the bottom
        row["bbox"] = [x1 + 0.1 * w, y1, x2, y2 - 0.2 * h]
    return row


def test_read_statistics_projects_the_cad_box_against_the_annotated_box(tmp_path):
    rows = [object_row(a) for a in (10.0, 80.0, 200.0)]
    rows.append(object_row(30.0, split="test"))                       # not a training object
    rows.append(object_row(40.0, has_viewpoint=False))                # no viewpoint
    rows.append(object_row(50.0, distance=0.0, bbox=[1, 1, 5, 5]))    # coarse: a view, no truncation
    rows.append(object_row(60.0, cad_index=9, bbox=[1, 1, 5, 5]))     # a CAD model the file lacks
    path = tmp_path / "annotations.h5"
    write_annotations(path, rows, {("car", 1): CUBE})
    stats = read_statistics(path, ("train",))
    np.testing.assert_allclose(stats.views["car"][:, 0], [10, 80, 200, 50, 60])
    np.testing.assert_allclose(stats.truncations["car"], [[0.1, 0.0, 0.0, -0.2]] * 3, atol=1e-9)
    # the distance-0 object is a view of the statistics but not of the view density
    dist = class_distributions(["car"], stats, DensitySettings(min_objects=2))["car"]
    assert dist.facts()["objects"] == {"views": 4, "truncations": 3}


def test_read_statistics_of_a_file_without_objects_is_one_line(tmp_path):
    path = tmp_path / "annotations.h5"
    with h5py.File(path, "w") as fh:
        fh.create_group("objects")
    with pytest.raises(InputError, match=r"annotations.h5.*has no dataset"):
        read_statistics(path, ("train",))
