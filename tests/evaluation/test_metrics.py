"""posepipe.evaluation.metrics on constructed errors, against scipy and hand-computed answers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from posepipe.core.errors import InputError
from posepipe.evaluation import metrics as M
from posepipe.geometry import so3


def test_rotation_errors_equal_scipy_magnitude():
    rng = np.random.default_rng(0)
    a = Rotation.random(500, random_state=1).as_matrix()
    b = Rotation.random(500, random_state=2).as_matrix()
    expected = np.rad2deg((Rotation.from_matrix(a).inv() * Rotation.from_matrix(b)).magnitude())
    np.testing.assert_allclose(M.rotation_errors_deg(a, b), expected, atol=1e-7)
    assert rng is not None


def test_geodesic_error_is_the_frobenius_norm_of_logm_not_the_spectral_norm_sqrt2_case():
    """The sqrt(2) case: for R1 and R2 = R1 exp(60 deg about an axis), ||logm(R1^T R2)||_F / sqrt(2)
    is 60 degrees (the geodesic angle) and ||logm(R1^T R2)||_2 / sqrt(2), what Render-for-CNN's
    MATLAB evaluator takes (MATLAB's norm of a matrix is the spectral norm), is 60 / sqrt(2) =
    42.4 degrees. posepipe's error is the first; its ``spectral-norm`` option is the second. Both
    computed here independently of posepipe, with scipy's logm and numpy's matrix norms."""
    from scipy.linalg import logm

    r1 = Rotation.from_euler("ZXZ", [35.0, 110.0, -20.0], degrees=True).as_matrix()
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    r2 = r1 @ Rotation.from_rotvec(np.deg2rad(60.0) * axis).as_matrix()
    log = np.real(logm(r1.T @ r2))
    frobenius = np.rad2deg(np.linalg.norm(log, "fro") / np.sqrt(2))
    spectral = np.rad2deg(np.linalg.norm(log, 2) / np.sqrt(2))
    assert frobenius == pytest.approx(60.0, abs=1e-9) and spectral == pytest.approx(60.0 / np.sqrt(2), abs=1e-9)
    assert abs(frobenius - spectral) > 17.0  # the two evaluators differ by 17.6 degrees here
    ours = float(M.rotation_errors_deg(r1[None], r2[None])[0])
    assert ours == pytest.approx(frobenius, abs=1e-9)
    assert float(M.rotation_errors_deg(r1[None], r2[None], M.SPECTRAL_NORM)[0]) == pytest.approx(spectral, abs=1e-9)
    # what it does to Acc_pi/6: 35 degrees is wrong by the geodesic, right by the spectral norm
    r3 = r1 @ Rotation.from_rotvec(np.deg2rad(35.0) * axis).as_matrix()
    assert M.summarize_errors(M.rotation_errors_deg(r1[None], r3[None]))[M.ACC] == 0.0
    assert M.summarize_errors(M.rotation_errors_deg(r1[None], r3[None], M.SPECTRAL_NORM))[M.ACC] == 1.0
    with pytest.raises(InputError, match="unknown error measure"):
        M.rotation_errors_deg(r1[None], r2[None], "frobenius")


@given(st.floats(0.5, 179.0), st.integers(0, 10_000))
@settings(max_examples=40, deadline=None)
def test_spectral_norm_option_equals_scipy_logm_spectral_norm(angle, seed):
    """Over random pairs (angles away from the half-turn, where logm is not unique): the
    spectral-norm evaluator equals ||logm||_2 / sqrt(2) and the default ||logm||_F / sqrt(2)."""
    from scipy.linalg import logm

    r1 = Rotation.random(random_state=seed).as_matrix()
    axis = np.random.default_rng(seed).normal(size=3)
    r2 = r1 @ Rotation.from_rotvec(np.deg2rad(angle) * axis / np.linalg.norm(axis)).as_matrix()
    log = np.real(logm(r1.T @ r2))
    assert float(M.rotation_errors_deg(r1[None], r2[None])[0]) == pytest.approx(
        np.rad2deg(np.linalg.norm(log, "fro") / np.sqrt(2)), abs=1e-6)
    assert float(M.rotation_errors_deg(r1[None], r2[None], M.SPECTRAL_NORM)[0]) == pytest.approx(
        np.rad2deg(np.linalg.norm(log, 2) / np.sqrt(2)), abs=1e-6)


def test_summaries_by_hand():
    s = M.summarize_errors([5.0, 10.0, 40.0])
    assert s == {"MedErr": 10.0, "Acc_pi/6": pytest.approx(2 / 3), "n": 3}
    # exactly 30 degrees is not under pi/6
    assert M.summarize_errors([30.0, 29.999])["Acc_pi/6"] == 0.5
    # a missing prediction (NaN) is a failure, never an improvement
    assert M.summarize_errors([1.0, np.nan, np.nan]) == {"MedErr": None, "Acc_pi/6": pytest.approx(1 / 3), "n": 3}
    assert M.summarize_errors([]) == {"MedErr": None, "Acc_pi/6": None, "n": 0}


def test_class_mean_is_mean_of_class_values():
    errors = [1.0, 2.0, 3.0, 100.0]
    classes = ["car", "car", "car", "bus"]
    out = M.class_metrics(errors, classes)
    assert out["classes"] == ["bus", "car"]  # Pascal3D+ class order
    assert out["per_class"]["car"]["MedErr"] == 2.0 and out["per_class"]["bus"]["MedErr"] == 100.0
    assert out["mean"]["MedErr"] == 51.0  # not the median over objects (3.0 would be that)
    assert out["mean"]["Acc_pi/6"] == 0.5
    with pytest.raises(InputError, match="unknown class"):  # outside the data set's list given
        M.class_metrics([1.0], ["person"], class_order=("bus", "car"))


def test_trials_mean_and_sample_std():
    t1 = M.class_metrics([10.0, 20.0], ["car", "car"])
    t2 = M.class_metrics([20.0, 30.0], ["car", "car"])
    agg = M.aggregate_trials([t1, t2])
    assert agg["per_class"]["car"]["MedErr"] == {"mean": 20.0, "std": pytest.approx(np.sqrt(50.0)), "trials": 2}
    assert M.aggregate_trials([t1])["mean"]["MedErr"]["std"] is None


def test_azimuth_bins_centred_on_zero():
    # 8 bins of 45 degrees: bin 0 is [0, 22.5) and (337.5, 360); 337.5 itself is in bin 7 (toolkit)
    az = np.array([0.0, 22.4, 22.5, 337.5, 337.6, 337.4, 359.9, -10.0, 90.0, 360.0, np.nan])
    np.testing.assert_array_equal(M.azimuth_bins(az, 8), [0, 0, 1, 7, 0, 7, 0, 0, 2, 0, -1])
    np.testing.assert_array_equal(M.azimuth_bins([44.9, 45.0, 135.0, 315.0, 315.5], 4), [0, 1, 2, 3, 0])
    with pytest.raises(InputError):
        M.azimuth_bins([0.0], 0)


@settings(max_examples=60, deadline=None)
@given(st.floats(-179, 179), st.floats(-85, 85), st.floats(-170, 170), st.floats(0, 90))
def test_conversions_round_trip_and_error_in_both_conventions(az, el, th, shift):
    """A rotation given in either convention yields the same angles and both rotations; an azimuth
    shift is a pure rotation about the object's z axis, so its camera error equals the shift."""
    truth = so3.angles_to_both(az, el, th)
    for convention, key in (("camera", "rotation"), ("paper", "rotation_paper")):
        back = so3.rotations_in_both(truth[key][None], convention)
        # the paper form loses the sign of the elevation, and az vs theta at elevation 0 (gimbal lock)
        if convention == "camera" or el >= 0.5:
            np.testing.assert_allclose(back["rotation"][0], truth["rotation"], atol=1e-8)
            np.testing.assert_allclose(back["rotation_paper"][0], truth["rotation_paper"], atol=1e-8)
    moved = so3.angles_to_both(az + shift, el, th)
    assert M.rotation_errors_deg(moved["rotation"], truth["rotation"]) == pytest.approx(shift, abs=1e-6)
    assert M.rotation_errors_deg(moved["rotation_paper"], truth["rotation_paper"]) == pytest.approx(shift, abs=1e-6)


def test_paper_and_camera_errors_differ_as_the_readme_says():
    # ../shared/paper/README.md: (30, 5, 0) against (0, 5, 30): 2.6 degrees in the paper's form, 44 in the camera's
    a, b = so3.angles_to_both(30, 5, 0), so3.angles_to_both(0, 5, 30)
    assert M.rotation_errors_deg(a["rotation_paper"], b["rotation_paper"]) == pytest.approx(2.6, abs=0.05)
    assert M.rotation_errors_deg(a["rotation"], b["rotation"]) == pytest.approx(44.0, abs=0.5)


def _find_interval(azimuth, k):
    """Line-by-line port of the toolkit's find_interval with its interval vector (0-based result)."""
    w = 360.0 / k
    a = [0.0] + [w / 2 + j * w for j in range(k)]
    i = 0
    for i in range(1, len(a) + 1):
        if azimuth < a[i - 1]:
            break
    ind = i - 1
    if azimuth > a[-1]:
        ind = 1
    return ind - 1


@pytest.mark.parametrize("k", [4, 8, 16, 24])
def test_azimuth_bins_on_every_edge_follow_the_toolkit(k):
    w = 360.0 / k
    edges = [w / 2 + j * w for j in range(k)]
    # hand-worked: edge j opens bin j+1, except the last edge 360 - w/2, which closes bin K-1
    expected = [j + 1 for j in range(k - 1)] + [k - 1]
    np.testing.assert_array_equal(M.azimuth_bins(edges, k), expected)
    assert M.azimuth_bins([360.0 - w / 2 + 1e-9], k).tolist() == [0]
    assert M.azimuth_bins([0.0], k).tolist() == [0]
    # and every multiple of 7.5 degrees (all coarse azimuths are multiples of 15) as the port says
    grid = np.arange(0.0, 360.0, 7.5)
    assert M.azimuth_bins(grid, k).tolist() == [_find_interval(a, k) for a in grid]


@pytest.mark.parametrize("k", [4, 8, 16, 24])
def test_avp_with_ground_truth_and_detections_on_bin_edges(k):
    """Ground truth exactly on every edge; a detection on the same edge, and one a degree below
    it. Toolkit: edge j < K-1 opens bin j+1 (the one below is wrong), the last edge closes bin K-1
    (the one below is right)."""
    from posepipe.pascal3d import detections as D
    w = 360.0 / k
    edges = np.array([w / 2 + j * w for j in range(k)])
    gt_bins = M.azimuth_bins(edges, k)
    same = M.azimuth_bins(edges, k) == gt_bins
    below = M.azimuth_bins(edges - 1.0, k) == gt_bins
    assert same.all()
    assert below.tolist() == [False] * (k - 1) + [True]
    # AVP over k true positives (one ground truth each, in edge order, scores falling) with the
    # predictions a degree below the edges: only the last (lowest-scored) one has the right view,
    # so the right-pose precision is 1/k at the last rank (made monotone: 1/k everywhere) -> 1/k
    # (with 315 in bin 0 it would be 0 for every K)
    tp = np.ones(k, dtype=bool)
    scores = np.linspace(1.0, 0.5, k)
    out = D.detection_curves(scores, tp, k, {"AVP": below})
    assert out["AVP"] == pytest.approx(1.0 / k)
    assert D.detection_curves(scores, tp, k, {"AVP": same})["AVP"] == pytest.approx(1.0)


# --------------------------------------------------------------------------- standard errors

def _three_classes(rng, sizes=(40, 60, 80)):
    classes = np.concatenate([[c] * n for c, n in zip(("car", "bus", "chair"), sizes)])
    errors = np.concatenate([rng.gamma(2.0, scale, n) for scale, n in zip((4.0, 8.0, 12.0), sizes)])
    return errors, classes


def test_mederr_standard_error_equals_scipy_stratified_bootstrap():
    """The oracle: scipy.stats.bootstrap with one sample a class (resampled independently, so
    within classes) and the mean of the class medians as the statistic."""
    from scipy.stats import bootstrap

    errors, classes = _three_classes(np.random.default_rng(3))
    samples = tuple(errors[classes == c] for c in sorted(set(classes)))
    oracle = bootstrap(samples, lambda *s, axis=-1: np.mean([np.median(x, axis=axis) for x in s], axis=0),
                       n_resamples=6000, paired=False, vectorized=True, method="percentile",
                       random_state=1).standard_error
    ours = M.mederr_standard_error(errors, classes, n_resamples=6000)
    assert ours == pytest.approx(oracle, rel=0.06)
    # the statistic of the draws is the metric itself: the replicates centre on the MedErr
    mederr = M.class_metrics(errors, classes)["mean"]["MedErr"]
    replicates = M.mederr_replicates(errors, M.bootstrap_draws(classes, 6000))
    assert abs(np.mean(replicates) - mederr) < 3 * ours


def test_mederr_standard_error_halves_with_4x_objects_and_is_one_trials_for_repeated_trials():
    small, classes = _three_classes(np.random.default_rng(4), (50, 50, 50))
    # each class's errors four times over: the same distribution, 4x the objects
    large = np.concatenate([np.tile(small[classes == c], 4) for c in ("car", "bus", "chair")])
    large_classes = np.repeat(["car", "bus", "chair"], 200)
    ratio = M.mederr_standard_error(small, classes) / M.mederr_standard_error(large, large_classes)
    assert 1.7 < ratio < 2.3  # sqrt(4)
    # the same errors in two trials: the standard error of their mean is that of one trial
    one = M.mederr_standard_error(small, classes)
    assert M.mederr_standard_error(np.stack([small, small]), classes) == pytest.approx(one)


def test_paired_difference_cancels_what_two_models_share():
    errors, classes = _three_classes(np.random.default_rng(5))
    worse = errors + 1.0  # the same hard objects, one degree worse on each
    difference, se = M.mederr_difference(errors, worse, classes)
    assert difference == pytest.approx(1.0)
    assert se < 1e-9 < 0.5 < M.mederr_standard_error(errors, classes)
    # reversed, the sign flips; a different seed gives the same (exact) answer here
    assert M.mederr_difference(worse, errors, classes, seed=9)[0] == pytest.approx(-1.0)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_paired_difference_is_seeded_and_antisymmetric(seed):
    rng = np.random.default_rng(seed)
    a, classes = _three_classes(rng, (12, 7, 9))
    b = a + rng.normal(0.0, 3.0, a.shape)
    d1, se1 = M.mederr_difference(a, b, classes, n_resamples=300, seed=seed)
    d2, se2 = M.mederr_difference(b, a, classes, n_resamples=300, seed=seed)
    assert d1 == pytest.approx(-d2) and se1 == pytest.approx(se2) and se1 > 0
    assert M.mederr_difference(a, b, classes, n_resamples=300, seed=seed) == (d1, se1)
    assert d1 == pytest.approx(M.class_metrics(b, classes)["mean"]["MedErr"]
                               - M.class_metrics(a, classes)["mean"]["MedErr"])


def test_standard_error_none_when_a_class_cannot_be_resampled_and_mismatch_is_an_error():
    errors = np.array([1.0, 2.0, 3.0])
    assert M.mederr_standard_error(errors, ["car", "car", "bus"]) is None
    assert M.mederr_standard_error([1.0, np.nan, 2.0, 3.0], ["car"] * 4) is None  # a missing prediction
    with pytest.raises(InputError, match="same objects"):
        M.mederr_difference(errors, errors[:2], ["car"] * 3)


def test_class_metrics_of_another_data_sets_classes():
    """ObjectNet3D's classes are scored (in the data set's order), not refused as unknown; a
    class list given refuses the others."""
    out = M.class_metrics([10.0, 20.0, 40.0, 50.0], ["cup", "can", "cup", "washing_machine"])
    assert out["classes"] == ["can", "cup", "washing_machine"]
    assert out["per_class"]["cup"]["MedErr"] == 25.0 and out["mean"]["MedErr"] == pytest.approx((20 + 25 + 50) / 3)
    with pytest.raises(InputError, match="unknown class names"):
        M.class_metrics([1.0], ["cup"], class_order=["can"])
