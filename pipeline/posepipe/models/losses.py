"""The losses of the paper's models, per sample, and the prediction each model makes.

Notation: ``y*`` the target pose, ``z_k`` the K key poses (dictionary centers of
the sample's category), ``l*`` the true bin, ``p`` the Bin network's softmax, ``l`` its argmax,
``dy`` the Delta output (one Delta network) or ``dy^k`` the k-th bin's Delta (``+`` models),
``L_R`` the geodesic loss, ``alpha`` its weight.

Convention: axis-angle, quaternion order (posepipe.geometry): poses are axis-angle vectors
    (radians, 3 numbers) or quaternions (4 numbers), in the run's target convention, camera or
    paper (posepipe.geometry); the loss does not care which.
Convention: ``L_R`` is the geodesic angle in radians (``rotvec_geodesic_distance`` /
    ``quat_geodesic_distance`` / ``rotmat_geodesic_distance`` of :mod:`posepipe.geometry.so3_torch`: finite
    gradients at angle 0 and pi); it is not squared.
Convention: ``g(z, dy)`` is ``z + dy`` for axis-angle and ``(z + dy) / ||z + dy||`` for
    quaternions; ``mr`` / ``mr+`` use ``R(z) exp(dy)`` (right multiplication, dy in the
    tangent space at z); ``mle`` / ``mle+`` predict ``R(z) exp(dy)`` too (dy approximates
    ``log(R(z)^T R*)``).
Convention: ``ms`` targets ``y* - z_{l*}`` are plain differences of canonical vectors
    (quaternions with ``w >= 0``, not re-signed towards each other).

Every function returns one loss per sample, shape (N,); the training loop averages them.
Cross-entropy and KL use natural logarithms; KL(p* || p) = sum_k p*_k (log p*_k - log p_k)
with 0 log 0 = 0.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from posepipe.geometry import so3_torch as geo
from posepipe.models.kinds import ModelKind, model_kind  # noqa: F401  (the models' kinds, stated once there)
from posepipe.names import AXIS_ANGLE_ONLY, MODELS, REPRS  # noqa: F401  (the vocabulary, stated once there)

POSE_DIM = {"axis-angle": 3, "quaternion": 4}


# --------------------------------------------------------------------------- geometry helpers

def geodesic(repr: str, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """L_R between poses (..., d) in radians."""
    if repr == "axis-angle":
        return geo.rotvec_geodesic_distance(a, b)
    return geo.quat_geodesic_distance(a, b)


def compose(repr: str, z: torch.Tensor, dy: torch.Tensor) -> torch.Tensor:
    """g(z, dy): ``z + dy`` (axis-angle) or ``(z + dy) / ||z + dy||`` (quaternion)."""
    s = z + dy
    if repr == "quaternion":
        s = s / geo.safe_norm(s).clamp(min=1e-12)[..., None]
    return s


def to_rotmat(repr: str, pose: torch.Tensor) -> torch.Tensor:
    if repr == "axis-angle":
        return geo.rotvec_to_rotmat(pose)
    return geo.quat_to_rotmat(pose)


def _delta_per_bin(delta: torch.Tensor, k: int) -> torch.Tensor:
    """(N, K, d) Delta outputs: the per-bin ones, or the one Delta repeated for every bin."""
    return delta if delta.dim() == 3 else delta[:, None, :].expand(-1, k, -1)


def _pick(per_bin: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Row ``index[n]`` of ``per_bin[n]``: (N, K, d), (N,) -> (N, d)."""
    return per_bin.gather(1, index[:, None, None].expand(-1, 1, per_bin.shape[-1])).squeeze(1)


def _kl(soft: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    return F.kl_div(F.log_softmax(logits, -1), soft, reduction="none").sum(-1)


# --------------------------------------------------------------------------- losses

def per_sample_loss(model: str, repr: str, outputs: dict, target: torch.Tensor, label: torch.Tensor | None = None,
                    soft_label: torch.Tensor | None = None, centers: torch.Tensor | None = None,
                    alpha: float = 1.0) -> torch.Tensor:
    """The loss of ``model`` for each sample, shape (N,).

    ``outputs``: the network's dict (``pose`` (N, d) for regression; ``logits`` (N, K);
    ``delta`` (N, d) or (N, K, d) for Bin & Delta). ``target`` (N, d) is y*, ``label`` (N,)
    l*, ``soft_label`` (N, K) p*, ``centers`` (N, K, d) the key poses of each sample's
    category.
    """
    kind = model_kind(model)
    if kind.family == "regression":
        pose = outputs["pose"]
        if model == "re":
            return ((target - pose) ** 2).sum(-1)
        return geodesic(repr, target, pose)
    logits = outputs["logits"]
    ce = F.cross_entropy(logits, label, reduction="none")
    if kind.family == "classification":
        return ce
    k = logits.shape[-1]
    delta = _delta_per_bin(outputs["delta"], k)
    base = kind.base
    if base == "ms":
        z_true = _pick(centers, label)
        return alpha * (((target - z_true) - _pick(delta, label)) ** 2).sum(-1) + ce
    if base == "mle":
        with torch.no_grad():
            z_true = _pick(centers, label)
            log_target = geo.rotmat_to_rotvec(to_rotmat(repr, z_true).transpose(-1, -2)
                                              @ to_rotmat(repr, target))
        return ce + alpha * ((log_target - _pick(delta, label)) ** 2).sum(-1)
    if base in ("mg", "mx"):
        best = logits.argmax(-1)
        geodesic_term = geodesic(repr, target, compose(repr, _pick(centers, best), _pick(delta, best)))
    elif base == "mr":
        best = logits.argmax(-1)
        predicted = to_rotmat(repr, _pick(centers, best)) @ geo.rotvec_to_rotmat(_pick(delta, best))
        geodesic_term = geo.rotmat_geodesic_distance(to_rotmat(repr, target), predicted)
    elif base in ("mp", "mxp"):
        p = F.softmax(logits, -1)
        per_bin = geodesic(repr, target[:, None, :].expand_as(centers), compose(repr, centers, delta))
        geodesic_term = (p * per_bin).sum(-1)
    else:  # pragma: no cover - model_kind lists every model
        raise ValueError(model)
    classification_term = _kl(soft_label, logits) if kind.uses_soft_labels else ce
    return alpha * geodesic_term + classification_term


# --------------------------------------------------------------------------- prediction

def predict_rotmat(model: str, repr: str, outputs: dict, centers: torch.Tensor | None = None) -> torch.Tensor:
    """The rotation (N, 3, 3) each model predicts, in the run's convention.

    Regression: ``R(y)``; classification: ``R(z_l)``; Bin & Delta: ``g(z_l, dy^l)`` with ``l``
    the argmax of the Bin network (``R(z_l) exp(dy^l)`` for ``mr`` and ``mle``).
    """
    kind = model_kind(model)
    if kind.family == "regression":
        return to_rotmat(repr, outputs["pose"])
    logits = outputs["logits"]
    best = logits.argmax(-1)
    z = _pick(centers, best)
    if kind.family == "classification":
        return to_rotmat(repr, z)
    dy = _pick(_delta_per_bin(outputs["delta"], logits.shape[-1]), best)
    if kind.base in ("mr", "mle"):
        return to_rotmat(repr, z) @ geo.rotvec_to_rotmat(dy)
    return to_rotmat(repr, compose(repr, z, dy))
