"""Every model's loss on one hand-made batch against the paper's released code's definition of it.

The released code (JHUVisionLab/multi-modal-regression, PyTorch 0.3 / 0.4) forwards the real and
the rendered half of a batch separately and adds the two halves' losses; each half's loss is
built from ``nn.CrossEntropyLoss()``, ``nn.MSELoss()`` and ``nn.KLDivLoss()`` with their default
reduction of that PyTorch, the mean over every element (N, N x d, N x K), and the mean over the
half of its geodesic losses. The numbers below follow those definitions in NumPy, written here
from the formulas (nothing of posepipe's code, nothing copied): the cross-entropy from a
log-softmax, the axis-angle geodesic angle through the dot product of the two half-angle
quaternions (``axisAngle.geodesic_loss``), ``R(z) exp(dy)`` by Rodrigues' formula, ``log`` of a
rotation by its trace and skew part, soft labels ``exp(-gamma ||y - z_k||^2)`` normalised, the
true bin the nearest key pose (``KMeans.predict``). posepipe averages its per-sample losses
over the whole batch instead of adding two half-batch means: with halves of equal size its
batch loss is half of the released code's (the factor 2 docs/train.md states), which the test
applies. Each model's alpha is the paper's (docs/train.md; M_S+ at alpha = 1, where its
equation's alpha on the classification term and the released code's on the regression term agree).

Convention: axis-angle vectors in radians, quaternions (w, x, y, z) (posepipe.geometry).
"""

import numpy as np
import pytest
import torch

from posepipe.models.losses import per_sample_loss
from posepipe.names import MODELS

K = 3
CENTERS = np.array([[0.1, 0.2, -0.1], [1.0, -0.5, 0.3], [-0.4, 1.2, 0.8]])
TARGETS = np.array([[0.15, 0.3, -0.2], [0.9, -0.35, 0.5], [-0.6, 1.0, 0.7], [0.5, 0.4, 0.0]])
REAL, RENDERED = [0, 1], [2, 3]  # the two half-batches
LOGITS = np.array([[1.2, -0.3, 0.4], [0.1, 0.2, 0.9], [-0.5, 0.2, 1.4], [0.3, 0.5, -0.2]])
DELTA = np.array([[0.05, -0.02, 0.1], [-0.08, 0.04, 0.03], [0.02, 0.07, -0.06], [0.1, -0.1, 0.05]])
RNG = np.random.default_rng(7)
PER_BIN_DELTA = RNG.normal(scale=0.08, size=(4, K, 3))
POSE = TARGETS + np.array([[0.2, -0.1, 0.05], [-0.15, 0.1, 0.2], [0.1, 0.3, -0.1], [-0.2, -0.05, 0.1]])
GAMMA = 0.5
ALPHA = {"ms": 1.0, "ms+": 1.0, "mg": 1.0, "mg+": 10.0, "mr": 1.0, "mr+": 10.0, "mp": 1.0, "mp+": 10.0,
         "mx": 1.0, "mx+": 10.0, "mxp": 1.0, "mxp+": 1.0, "mle": 1.0, "mle+": 1.0}


# --------------------------------------------------------------------------- the released definitions

def log_softmax(logits):
    shifted = logits - logits.max(-1, keepdims=True)
    return shifted - np.log(np.exp(shifted).sum(-1, keepdims=True))


def cross_entropy(logits, labels):  # nn.CrossEntropyLoss(): mean over the half
    return float(-log_softmax(logits)[np.arange(len(labels)), labels].mean())


def mse(a, b):  # nn.MSELoss(): mean over N x d
    return float(((a - b) ** 2).mean())


def kl_div(logits, soft):  # nn.KLDivLoss()(log_softmax, soft): mean over N x K
    return float((soft * (np.log(soft) - log_softmax(logits))).mean())


def axis_angle_geodesic(pred, true):
    """2 acos |<q(pred), q(true)>| of the half-angle quaternions, per sample."""
    a, b = np.linalg.norm(pred, axis=-1), np.linalg.norm(true, axis=-1)
    u, v = pred / a[..., None], true / b[..., None]
    dot = np.cos(a / 2) * np.cos(b / 2) + np.sin(a / 2) * np.sin(b / 2) * (u * v).sum(-1)
    return 2 * np.arccos(np.clip(np.abs(dot), -1 + 1e-6, 1 - 1e-6))


def quaternion_geodesic(pred, true):
    pred = pred / np.linalg.norm(pred, axis=-1, keepdims=True)
    return 2 * np.arccos(np.clip(np.abs((pred * true).sum(-1)), -1 + 1e-6, 1 - 1e-6))


def rodrigues(v):
    theta = np.linalg.norm(v)
    x, y, z = v / theta
    skew = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(theta) * skew + (1 - np.cos(theta)) * skew @ skew


def log_map(r):
    theta = np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2
    return theta * axis / np.linalg.norm(axis)


def true_bins(targets):
    return ((targets[:, None] - CENTERS[None]) ** 2).sum(-1).argmin(-1)


def soft_labels(targets):
    w = np.exp(-GAMMA * ((targets[:, None] - CENTERS[None]) ** 2).sum(-1))
    return w / w.sum(-1, keepdims=True)


def softmax(logits):
    return np.exp(log_softmax(logits))


def released_half(model, rows, repr="axis-angle"):
    """The released code's loss of one half-batch (its rows of the batch)."""
    y, logits = TARGETS[rows], LOGITS[rows]
    label, predicted = true_bins(y), logits.argmax(-1)
    n = np.arange(len(rows))
    plus = model.endswith("+")
    delta = PER_BIN_DELTA[rows] if plus else np.repeat(DELTA[rows][:, None], K, 1)
    if repr == "quaternion":
        y, centers, delta = QUAT_TARGETS[rows], QUAT_CENTERS, np.repeat(QUAT_DELTA[rows][:, None], K, 1)
        label = ((y[:, None] - centers[None]) ** 2).sum(-1).argmin(-1)
    else:
        centers = CENTERS
    base, alpha = model.rstrip("+"), ALPHA.get(model, 1.0)
    if model == "re":
        return mse(QUAT_POSE[rows] if repr == "quaternion" else POSE[rows], y)
    if model == "rg":
        if repr == "quaternion":
            return float(quaternion_geodesic(QUAT_POSE[rows], y).mean())
        return float(axis_angle_geodesic(POSE[rows], y).mean())
    ce = cross_entropy(logits, label)
    if model == "c":
        return ce
    if base in ("mx", "mxp"):
        ce = kl_div(logits, soft_labels(y))  # the classification term of the soft-label models
    if base == "ms":  # SimpleLoss / loss_m0: ce + alpha mse(delta of the model's bin, y - z_{l*})
        return ce + alpha * mse(delta[n, predicted], y - centers[label])
    if base == "mle":  # the log-Euclidean model: the residual of the predicted bin
        residual = np.stack([log_map(rodrigues(centers[b]).T @ rodrigues(t)) for b, t in zip(predicted, y)])
        return ce + alpha * mse(delta[n, predicted], residual)
    if base in ("mg", "mx"):  # GeodesicLoss / RelaXedLoss: the predicted bin's key pose + its delta
        composed = centers[predicted] + delta[n, predicted]
        geodesic = quaternion_geodesic(composed, y) if repr == "quaternion" else axis_angle_geodesic(composed, y)
        return ce + alpha * float(geodesic.mean())
    if base == "mr":  # RiemannianLoss: R(z_l) exp(dy) against R(y*)
        angles = [np.arccos(np.clip((np.trace((rodrigues(centers[b]) @ rodrigues(d)).T @ rodrigues(t)) - 1) / 2,
                                    -1 + 1e-6, 1 - 1e-6)) for b, d, t in zip(predicted, delta[n, predicted], y)]
        return ce + alpha * float(np.mean(angles))
    # ProbabilisticLoss / RelaXedProbabilisticLoss (+ Multires): sum_k p_k L_R(y, z_k + dy^k), mean over the half
    per_bin = np.stack([axis_angle_geodesic(centers[k] + delta[:, k], y) for k in range(K)], axis=1)
    expected = float((softmax(logits) * per_bin).sum(-1).mean())
    return ce + alpha * expected


def to_quaternion(v):
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    q = np.concatenate([np.cos(angle / 2), np.sin(angle / 2) * v / angle], axis=-1)
    return q * np.where(q[:, :1] < 0, -1, 1)


QUAT_TARGETS, QUAT_CENTERS, QUAT_POSE = to_quaternion(TARGETS), to_quaternion(CENTERS), to_quaternion(POSE)
QUAT_DELTA = RNG.normal(scale=0.05, size=(4, 4))


# --------------------------------------------------------------------------- posepipe

def posepipe_batch_loss(model, repr="axis-angle"):
    """posepipe's batch loss: the mean of its per-sample losses over the whole batch."""
    quaternion = repr == "quaternion"
    targets, centers = (QUAT_TARGETS, QUAT_CENTERS) if quaternion else (TARGETS, CENTERS)
    labels = ((targets[:, None] - centers[None]) ** 2).sum(-1).argmin(-1)
    out = {"pose": QUAT_POSE if quaternion else POSE, "logits": LOGITS,
           "delta": QUAT_DELTA if quaternion else PER_BIN_DELTA if model.endswith("+") else DELTA}
    out = {key: torch.tensor(value) for key, value in out.items()}
    loss = per_sample_loss(model, repr, out, torch.tensor(targets), torch.tensor(labels),
                           torch.tensor(soft_labels(TARGETS)), torch.tensor(np.repeat(centers[None], 4, 0)),
                           alpha=ALPHA.get(model, 1.0))
    return float(loss.mean())


@pytest.mark.parametrize("model", MODELS)
def test_loss_is_the_released_codes_half_batch_sum_over_two(model):
    released = released_half(model, REAL) + released_half(model, RENDERED)
    assert 2 * posepipe_batch_loss(model) == pytest.approx(released, abs=1e-6)


@pytest.mark.parametrize("model", ["re", "rg", "ms", "mg"])
def test_quaternion_loss_is_the_released_codes(model):
    released = released_half(model, REAL, "quaternion") + released_half(model, RENDERED, "quaternion")
    assert 2 * posepipe_batch_loss(model, "quaternion") == pytest.approx(released, abs=1e-6)


def test_the_batch_has_what_the_definitions_tell_apart():
    """The predicted bin differs from the true bin in some samples (so ms+, mle, mle+ and the
    argmax models would be caught using the wrong one), the soft labels are not one-hot and
    the geodesic errors are far from the released clamp's floor."""
    assert (LOGITS.argmax(-1) != true_bins(TARGETS)).any()
    assert (LOGITS.argmax(-1) == true_bins(TARGETS)).any()
    assert soft_labels(TARGETS).min() > 1e-3
    assert axis_angle_geodesic(POSE, TARGETS).min() > 0.05
