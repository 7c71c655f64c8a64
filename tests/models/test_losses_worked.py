"""Worked cases of every model family's loss, the expected numbers derived by hand from the
paper's equations (docs in posepipe.models.losses), not from a transcription of the code.

Rotations are chosen so the answer is known: about one axis the geodesic angle is the
difference of the angles; ``R_z(a) R_x(b)`` against ``R_z(a) R_x(c)`` is ``|b - c|``; a
half turn is pi; q and -q are the same rotation. Logits 0 over K = 4 bins give p = 1/4 and a
cross-entropy of ln 4; logits (0, ln 3, 0, 0) give p = (1/6, 1/2, 1/6, 1/6), argmax bin 1 and
a cross-entropy of ln 6 for label 0. KL((1/2, 1/2, 0, 0) || uniform) = ln 2. Squared errors are
the mean over the 3 coordinates and the KL divergence the mean over the K bins (``nn.MSELoss`` and
``nn.KLDivLoss`` of the released code, per sample).

Convention: axis-angle vectors in radians, quaternions (w, x, y, z) (posepipe.geometry).
"""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from posepipe.models.losses import per_sample_loss, predict_rotmat

PI = math.pi
LN4, LN6, LN2 = math.log(4), math.log(6), math.log(2)
ALPHA = 2.0


def t(*rows):
    return torch.tensor(np.array(rows, dtype=np.float64))


def T(x):
    return torch.tensor(np.array(x, dtype=np.float64))


def loss(model, target, label=0, logits=(0, 0, 0, 0), delta=None, centers=None, soft=None, pose=None,
         repr="axis-angle", alpha=ALPHA):
    out = {}
    if pose is not None:
        out["pose"] = t(pose)
    else:
        out["logits"] = t(logits)
    if delta is not None:
        out["delta"] = T(delta)
    value = per_sample_loss(model, repr, out, t(target), torch.tensor([label]),
                            None if soft is None else T(soft), None if centers is None else T(centers), alpha=alpha)
    assert value.shape == (1,)
    return float(value[0])


def rz_rx(a, b):
    """Axis-angle of R_z(a) R_x(b) (scipy only converts; the angles are set by hand)."""
    return (Rotation.from_rotvec([0, 0, a]) * Rotation.from_rotvec([b, 0, 0])).as_rotvec()


Z = [0.0, 0.0, 0.0]
CENTERS = [[Z, [0.4, 0, 0], [0, 0.8, 0], [PI, 0, 0]]]  # K = 4 key poses, geodesic 0, 0.4, 0.8, pi from identity


# --------------------------------------------------------------------------- regression

@pytest.mark.parametrize("target,pose,expected", [
    ([0, 0, 0.3], [0, 0, 0.3], 0.0),   # perfect
    ([0, 0, 0], [PI, 0, 0], PI),       # half a turn
    ([0, 0, 0.5], [0, 0, 0.2], 0.3),   # same axis
    ([0.2, 0, 0], [0, 0.2, 0], None),  # checked below against the re value
])
def test_rg_is_the_geodesic_angle(target, pose, expected):
    value = loss("rg", target, pose=pose)
    if expected is not None:
        assert value == pytest.approx(expected, abs=1e-9)
    else:
        assert 0.2 < value < 0.4  # two 0.2 rad rotations about orthogonal axes: between |a-b| and a+b


def test_rg_quaternion_cases():
    a = 0.15  # half angle
    assert loss("rg", [1, 0, 0, 0], pose=[1, 0, 0, 0], repr="quaternion") == pytest.approx(0, abs=1e-7)
    assert loss("rg", [1, 0, 0, 0], pose=[-1, 0, 0, 0], repr="quaternion") == pytest.approx(0, abs=1e-7)  # q ~ -q
    assert loss("rg", [1, 0, 0, 0], pose=[math.cos(a), 0, 0, math.sin(a)], repr="quaternion") == pytest.approx(2 * a)
    assert loss("rg", [1, 0, 0, 0], pose=[0, 1, 0, 0], repr="quaternion") == pytest.approx(PI)


def test_re_is_the_mean_squared_error_over_the_coordinates():
    assert loss("re", [0.1, 0.2, 0.3], pose=Z) == pytest.approx(0.14 / 3)
    assert loss("re", [0.1, 0.2, 0.3], pose=[0.1, 0.2, 0.3]) == 0.0


# --------------------------------------------------------------------------- classification

def test_c_is_the_cross_entropy_of_the_true_bin():
    assert loss("c", Z, label=2) == pytest.approx(LN4)
    assert loss("c", Z, label=0, logits=(0, math.log(3), 0, 0)) == pytest.approx(LN6)
    assert loss("c", Z, label=1, logits=(0, math.log(3), 0, 0)) == pytest.approx(math.log(2))


# --------------------------------------------------------------------------- Bin & Delta

@pytest.mark.parametrize("model", ["mg", "mg+"])
def test_mg_uses_the_argmax_bin_and_adds_alpha_geodesic(model):
    plus = model.endswith("+")

    def delta(dy, bin=1):
        if not plus:
            return [dy]
        rows = [[9.0, 9.0, 9.0]] * 4  # other bins' Deltas must not matter
        rows[bin] = dy
        return [rows]

    logits = (0, math.log(3), 0, 0)  # argmax bin 1 (z = (0.4, 0, 0)), label 0: ce ln 6
    assert loss(model, [0.5, 0, 0], logits=logits, delta=delta([0.1, 0, 0]), centers=CENTERS) == pytest.approx(LN6)
    assert loss(model, [0.3, 0, 0], logits=logits, delta=delta([0.1, 0, 0]), centers=CENTERS) == \
        pytest.approx(ALPHA * 0.2 + LN6)
    # argmax bin 3 (a half turn about x), target identity
    assert loss(model, Z, label=3, logits=(0, 0, 0, 5), delta=delta(Z, 3), centers=CENTERS) == \
        pytest.approx(ALPHA * PI + math.log(1 + 3 * math.exp(-5)))


def test_mg_quaternion_normalises_z_plus_delta():
    """z = identity, dy = (0, 0, 0, tan a): (z + dy) / |z + dy| = (cos a, 0, 0, sin a), a 2a rotation."""
    a = 0.15
    centers = [[[1, 0, 0, 0]] * 4]
    value = loss("mg", [1, 0, 0, 0], delta=[[0, 0, 0, math.tan(a)]], centers=centers, repr="quaternion")
    assert value == pytest.approx(ALPHA * 2 * a + LN4)


def test_ms_is_alpha_mean_squared_residual_of_the_true_bin_plus_ce():
    # true bin 1: z = (0.4, 0, 0); target (0.5, 0.1, 0): y - z = (0.1, 0.1, 0); dy = (0.1, 0, 0)
    assert loss("ms", [0.5, 0.1, 0], label=1, delta=[[0.1, 0, 0]], centers=CENTERS) == \
        pytest.approx(ALPHA * 0.01 / 3 + LN4)
    assert loss("ms", [0.5, 0.1, 0], label=1, delta=[[0.1, 0.1, 0]], centers=CENTERS) == pytest.approx(LN4)


def test_ms_plus_regresses_the_true_residual_with_the_predicted_bins_delta_alpha_on_ce():
    # true bin 1 (z = (0.4, 0, 0)): y - z = (0.1, 0.1, 0); logits (0, 0, ln 3, 0): predicted bin 2, ce ln 6
    rows = [[9.0, 9.0, 9.0]] * 4  # the other bins' Deltas must not matter
    rows[2] = [0.1, 0.0, 0.0]
    logits = (0, 0, math.log(3), 0)
    assert loss("ms+", [0.5, 0.1, 0], label=1, logits=logits, delta=[rows], centers=CENTERS) == \
        pytest.approx(ALPHA * LN6 + 0.01 / 3)


@pytest.mark.parametrize("model", ["mr", "mr+"])
def test_mr_composes_on_the_right(model):
    """R(z) exp(dy) with z = R_z(pi/2), dy = 0.5 about x; the target R_z(pi/2) R_x(0.75): residual 0.25.
    Left composition exp(dy) R(z) would give another angle."""
    centers = [[rz_rx(PI / 2, 0)] * 4]
    dy = [0.5, 0, 0]
    delta = [[dy] * 4] if model.endswith("+") else [dy]
    assert loss(model, rz_rx(PI / 2, 0.5), delta=delta, centers=centers) == pytest.approx(LN4, abs=1e-9)
    assert loss(model, rz_rx(PI / 2, 0.75), delta=delta, centers=centers) == pytest.approx(ALPHA * 0.25 + LN4)


@pytest.mark.parametrize("model", ["mle", "mle+"])
def test_mle_regresses_the_log_of_the_predicted_bins_residual(model):
    """log(R(z)^T R*) for z = R_z(pi/2), R* = R_z(pi/2) R_x(0.25) is (0.25, 0, 0); dy = (0.05, 0, 0).
    The predicted bin 2 has that z; the true bin 0 (the identity) must not matter."""
    centers = [[Z, Z, rz_rx(PI / 2, 0), Z]]
    dy = [0.05, 0, 0]
    delta = [[[9.0, 9.0, 9.0], [9.0, 9.0, 9.0], dy, [9.0, 9.0, 9.0]]] if model.endswith("+") else [dy]
    logits = (0, 0, math.log(3), 0)
    assert loss(model, rz_rx(PI / 2, 0.25), label=0, logits=logits, delta=delta, centers=centers) == \
        pytest.approx(ALPHA * 0.04 / 3 + LN6)


@pytest.mark.parametrize("model", ["mp", "mp+"])
def test_mp_is_the_expected_geodesic_over_the_softmax(model):
    delta = [[Z] * 4] if model.endswith("+") else [Z]
    expected = ALPHA * (0 + 0.4 + 0.8 + PI) / 4 + LN4
    assert loss(model, Z, delta=delta, centers=CENTERS) == pytest.approx(expected)
    # all mass on a bin whose z + dy equals the target: loss 0 + ce
    big = 40.0
    logits = (big, 0, 0, 0)
    assert loss(model, Z, logits=logits, delta=delta, centers=CENTERS) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("model", ["mx", "mxp"])
def test_soft_label_models_use_kl_instead_of_ce(model):
    soft = [[0.5, 0.5, 0.0, 0.0]]
    value = loss(model, Z, label=3, delta=[Z], centers=[[Z] * 4], soft=soft)
    assert value == pytest.approx(LN2 / 4)  # geodesic 0 (every z + dy is the target), KL / K = ln 2 / 4
    value = loss(model, [0.3, 0, 0], label=3, delta=[Z], centers=[[Z] * 4], soft=soft)
    assert value == pytest.approx(ALPHA * 0.3 + LN2 / 4)


# --------------------------------------------------------------------------- prediction

def test_prediction_of_the_argmax_bin_composed_by_hand():
    logits = t((0, math.log(3), 0, 0))
    per_bin = torch.zeros(1, 4, 3, dtype=torch.float64)
    per_bin[0, 1] = torch.tensor([0.1, 0, 0], dtype=torch.float64)
    r = predict_rotmat("mg+", "axis-angle", {"logits": logits, "delta": per_bin}, T(CENTERS)).numpy()[0]
    c, s = math.cos(0.5), math.sin(0.5)
    np.testing.assert_allclose(r, [[1, 0, 0], [0, c, -s], [0, s, c]], atol=1e-12)  # R_x(0.4 + 0.1)
    centers = T([[rz_rx(PI / 2, 0)] * 4])
    r = predict_rotmat("mr", "axis-angle", {"logits": t((0, 0, 0, 1)), "delta": T([[PI / 2, 0, 0]])}, centers)
    # R_z(90) R_x(90): x -> z... columns are the images of x, y, z: x -> (0, 1, 0), y -> (0, 0, 1), z -> (1, 0, 0)
    np.testing.assert_allclose(r.numpy()[0], [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-12)
