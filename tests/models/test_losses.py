"""Every model's loss against a direct NumPy/scipy evaluation of its equation; finite gradients."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from posepipe.models.losses import AXIS_ANGLE_ONLY, MODELS, model_kind, per_sample_loss, predict_rotmat

CASES = [(m, r) for m in MODELS for r in ("axis-angle", "quaternion")
         if not (r == "quaternion" and m in AXIS_ANGLE_ONLY)]
N, K = 6, 5


# --------------------------------------------------------------------------- NumPy oracle

def rot(repr, pose):
    """scipy Rotation of axis-angle or (w, x, y, z) quaternion rows."""
    pose = np.asarray(pose, dtype=np.float64)
    if repr == "axis-angle":
        return Rotation.from_rotvec(pose)
    return Rotation.from_quat(pose[..., [1, 2, 3, 0]])


def np_geodesic(repr, a, b):
    return (rot(repr, a).inv() * rot(repr, b)).magnitude()


def np_compose(repr, z, dy):
    s = z + dy
    return s / np.linalg.norm(s, axis=-1, keepdims=True) if repr == "quaternion" else s


def np_log_softmax(logits):
    m = logits.max(-1, keepdims=True)
    return logits - m - np.log(np.exp(logits - m).sum(-1, keepdims=True))


def np_loss(model, repr, out, target, label, soft, centers, alpha):
    kind = model_kind(model)
    n = len(target)
    if model == "re":
        return ((target - out["pose"]) ** 2).mean(-1)
    if model == "rg":
        return np_geodesic(repr, target, out["pose"])
    logp = np_log_softmax(out["logits"])
    p = np.exp(logp)
    ce = -logp[np.arange(n), label]
    if model == "c":
        return ce
    delta = out["delta"] if out["delta"].ndim == 3 else np.repeat(out["delta"][:, None], K, 1)
    best = out["logits"].argmax(-1)
    rows = np.arange(n)
    if kind.base == "ms":
        residual = target - centers[rows, label]
        if kind.per_bin:  # the predicted bin's Delta; alpha on the cross-entropy
            return alpha * ce + ((residual - delta[rows, best]) ** 2).mean(-1)
        return alpha * ((residual - delta[rows, label]) ** 2).mean(-1) + ce
    if kind.base == "mle":  # the residual of the predicted bin
        log_t = (rot(repr, centers[rows, best]).inv() * rot(repr, target)).as_rotvec()
        return ce + alpha * ((log_t - delta[rows, best]) ** 2).mean(-1)
    if kind.base in ("mg", "mx"):
        geo = np_geodesic(repr, target, np_compose(repr, centers[rows, best], delta[rows, best]))
    elif kind.base == "mr":
        predicted = rot(repr, centers[rows, best]) * Rotation.from_rotvec(delta[rows, best])
        geo = (Rotation.from_rotvec(target).inv() * predicted).magnitude()
    else:  # mp, mxp
        geo = np.array([[np_geodesic(repr, target[i:i + 1], np_compose(repr, centers[i, k], delta[i, k])[None])[0]
                         for k in range(K)] for i in range(n)])
        geo = (p * geo).sum(-1)
    if kind.uses_soft_labels:
        cls = (soft * (np.log(soft) - logp)).mean(-1)  # nn.KLDivLoss(): the mean over the K bins too
    else:
        cls = ce
    return alpha * geo + cls


def random_case(model, repr, seed):
    rng = np.random.default_rng(seed)
    d = 3 if repr == "axis-angle" else 4
    kind = model_kind(model)

    def poses(*shape):
        if repr == "axis-angle":
            return Rotation.random(int(np.prod(shape)), random_state=rng.integers(1 << 31)).as_rotvec().reshape(
                *shape, 3)
        q = rng.normal(size=(*shape, 4))
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        return q * np.where(q[..., :1] < 0, -1, 1)

    target = poses(N)
    centers = poses(N, K)
    label = rng.integers(0, K, N)
    soft = rng.dirichlet(np.ones(K), N)
    out = {}
    if kind.family == "regression":
        out["pose"] = poses(N)
    else:
        out["logits"] = rng.normal(size=(N, K)) * 2
    if kind.family == "bin-delta":
        out["delta"] = rng.normal(scale=0.3, size=(N, K, d) if kind.per_bin else (N, d))
    return out, target, label, soft, centers


def torch_loss(model, repr, out, target, label, soft, centers, alpha, requires_grad=False):
    t_out = {k: torch.tensor(v, dtype=torch.float64, requires_grad=requires_grad) for k, v in out.items()}
    loss = per_sample_loss(model, repr, t_out, torch.tensor(target), torch.tensor(label), torch.tensor(soft),
                           torch.tensor(centers), alpha=alpha)
    return loss, t_out


@pytest.mark.parametrize("model,repr", CASES)
def test_loss_equals_direct_numpy_evaluation(model, repr):
    for seed in range(3):
        out, target, label, soft, centers = random_case(model, repr, seed)
        alpha = 2.5
        loss, _ = torch_loss(model, repr, out, target, label, soft, centers, alpha)
        expected = np_loss(model, repr, out, target, label, soft, centers, alpha)
        np.testing.assert_allclose(loss.numpy(), expected, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("model,repr", CASES)
def test_gradients_are_finite_and_match_finite_differences(model, repr):
    """Directional derivatives of the summed loss along random directions (central differences)."""
    out, target, label, soft, centers = random_case(model, repr, 7)
    loss, t_out = torch_loss(model, repr, out, target, label, soft, centers, 1.0, requires_grad=True)
    loss.sum().backward()
    grads = {k: v.grad.numpy() for k, v in t_out.items()}
    for g in grads.values():
        assert np.isfinite(g).all()
    rng = np.random.default_rng(1)
    eps = 1e-6
    for _ in range(3):
        direction = {k: rng.normal(size=v.shape) for k, v in out.items()}
        plus = {k: v + eps * direction[k] for k, v in out.items()}
        minus = {k: v - eps * direction[k] for k, v in out.items()}
        numeric = (torch_loss(model, repr, plus, target, label, soft, centers, 1.0)[0].sum()
                   - torch_loss(model, repr, minus, target, label, soft, centers, 1.0)[0].sum()).item() / (2 * eps)
        analytic = sum((grads[k] * direction[k]).sum() for k in out)
        assert numeric == pytest.approx(analytic, rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("model,repr", CASES)
@pytest.mark.parametrize("angle", [0.0, np.pi])
def test_gradients_finite_at_zero_and_pi(model, repr, angle):
    """Prediction exactly at the target (angle 0) and half a turn away (angle pi)."""
    kind = model_kind(model)
    d = 3 if repr == "axis-angle" else 4
    target_rot = Rotation.from_rotvec([[0.3, -0.2, 0.5]] * N)
    off = Rotation.from_rotvec([[angle, 0.0, 0.0]] * N)
    predicted_rot = target_rot * off

    def as_pose(r):
        if repr == "axis-angle":
            return r.as_rotvec()
        q = r.as_quat()[:, [3, 0, 1, 2]]
        return q * np.where(q[:, :1] < 0, -1, 1)

    target = as_pose(target_rot)
    predicted = as_pose(predicted_rot)
    centers = np.repeat(predicted[:, None], K, 1)
    out = {}
    if kind.family == "regression":
        out["pose"] = predicted
    else:
        out["logits"] = np.zeros((N, K))
    if kind.family == "bin-delta":
        out["delta"] = np.zeros((N, K, d) if kind.per_bin else (N, d))
    loss, t_out = torch_loss(model, repr, out, target, np.zeros(N, dtype=np.int64), np.full((N, K), 1.0 / K),
                             centers, 1.0, requires_grad=True)
    loss.sum().backward()
    assert torch.isfinite(loss).all()
    for v in t_out.values():
        assert torch.isfinite(v.grad).all()


@pytest.mark.parametrize("model,repr", CASES)
def test_prediction_is_g_of_argmax_bin(model, repr):
    out, target, label, soft, centers = random_case(model, repr, 3)
    kind = model_kind(model)
    t_out = {k: torch.tensor(v) for k, v in out.items()}
    r = predict_rotmat(model, repr, t_out, torch.tensor(centers)).numpy()
    rows = np.arange(N)
    if kind.family == "regression":
        expected = rot(repr, out["pose"])
    else:
        best = out["logits"].argmax(-1)
        z = centers[rows, best]
        if kind.family == "classification":
            expected = rot(repr, z)
        else:
            delta = out["delta"] if out["delta"].ndim == 3 else np.repeat(out["delta"][:, None], K, 1)
            dy = delta[rows, best]
            if kind.base in ("mr", "mle"):
                expected = rot(repr, z) * Rotation.from_rotvec(dy)
            else:
                expected = rot(repr, np_compose(repr, z, dy))
    np.testing.assert_allclose(r, expected.as_matrix(), atol=1e-10)
