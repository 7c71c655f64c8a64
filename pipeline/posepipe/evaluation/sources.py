"""The three sources ``posepipe evaluate`` scores, one function each, and what they share.

* :func:`evaluate_run` predicts the crops of a split with every trial of a run,
* :func:`evaluate_predictions` scores a predictions file made elsewhere,
* :func:`evaluate_detections` scores detected boxes (AP / ARP / AVP), with the poses of a run's
  predictors, of the detections file, or none.

Each returns one record (:class:`PoseEvaluation`, :class:`DetectionEvaluation`);
:func:`metrics_record` joins them into the ``metrics.json`` document and
:func:`write_predictions` writes ``predictions.h5`` (both schemas in ``stages/evaluate.py``).
Nothing here knows the CLI or the stage executor: paths come in as a plain dict.

Convention: ``camera`` rotations ``Rz(-theta) Rx(90 + elevation) Rz(-azimuth)``, ``paper``
    rotations ``Rz(theta) Rx(elevation) Rz(azimuth)`` (degrees); a predictor's output is in its
    run's convention and converted through the angles (:func:`posepipe.geometry.so3.rotations_in_both`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from posepipe.core.errors import InputError
from posepipe.core.progress import progress
from posepipe.evaluation import metrics as M
from posepipe.evaluation import symmetry as Y
from posepipe.evaluation import test_sets as T
from posepipe.evaluation.config import EvaluateConfig
from posepipe.geometry import so3
from posepipe.io import contracts as C
from posepipe.io.h5 import read_strings, recorded_root, write_strings
from posepipe.io.runs import run_info, trial_dirs
from posepipe.names import ANGLE_KEYS, CONVENTIONS, convention_suffix, conventions_of
from posepipe.pascal3d import detections as detmod
from posepipe.pascal3d.layout import DATASET_ATTR, DATASET_CLASSES_ATTR, carried_attrs, class_order, dataset_classes
from posepipe.training.predict import TrialPredictions, predict_all


def rotation_key(convention: str) -> str:
    """The name of the rotations (3 x 3) in ``convention``: ``rotation`` (camera) or
    ``rotation_paper``, in the crops, the predictions and the trial records."""
    return "rotation" + convention_suffix(convention)


def error_key(convention: str) -> str:
    """The name of a trial's geodesic errors (degrees) in ``convention`` (``camera`` or
    ``paper``), in ``predictions.h5`` and in the trial records."""
    return "error" + convention_suffix(convention)


POSE_KEYS = tuple(rotation_key(c) for c in CONVENTIONS) + ANGLE_KEYS


@dataclass
class PoseEvaluation:
    """Pose errors of one source on the objects of one split (a run or a predictions file).

    ``rows`` (N,) annotation rows, ``classes`` (N,), ``truth`` the true poses (:data:`POSE_KEYS`),
    ``trials`` per trial the predicted poses plus ``error`` / ``error_paper`` (degrees,
    geodesic) and ``probabilities`` (or None), ``metrics[convention]`` the scores, ``symmetric``
    the symmetry-aware scores of the symmetric classes (:func:`symmetric_section`; None when no
    class of the objects has a symmetry).
    """

    source: str  # "run" | "predictions"
    rows: np.ndarray
    classes: np.ndarray
    truth: dict
    trials: list[dict]
    metrics: dict
    skipped_classes: list[str] = field(default_factory=list)
    run_info: dict | None = None
    predictors: list = field(default_factory=list, repr=False)
    unpredicted: int = 0  # objects of the test set a predictions file does not predict
    symmetric: dict | None = None


@dataclass
class DetectionEvaluation:
    """Detected boxes matched to the ground truth and scored: ``section`` is ``metrics.json``'s
    ``detection``; ``poses`` per trial the predicted poses of every detection row (or None)."""

    section: dict
    detections: detmod.Detections
    match: detmod.Match
    ground_truth: detmod.GroundTruth
    poses: list[dict] | None


# a trial's datasets in predictions.h5 that the report reads back (not its probabilities)
TRIAL_KEYS = POSE_KEYS + tuple(error_key(c) for c in conventions_of("both"))


# --------------------------------------------------------------------------- ground truth

def read_objects(path: Path) -> dict:
    """The ``objects`` columns of ``annotations.h5`` that evaluation needs (plus ``root``, ``count``)."""
    with C.open_input(path, "annotations", require=("objects/", "objects/class", "objects/split", "objects/image",
                                                    "objects/bbox")) as fh:
        g = fh["objects"]
        out = {}
        for name in ("class", "split", "image", "source"):
            if name in g:
                out[name] = np.asarray(read_strings(g[name]), dtype=object)
        for name in ("bbox", *ANGLE_KEYS, "rotation", "width", "height"):
            if name in g:
                out[name] = g[name][()].astype(np.float64)
        for name in ("difficult", "has_viewpoint", "truncated", "occluded"):
            out[name] = g[name][()].astype(bool) if name in g else np.zeros(len(out["class"]), bool)
        if "has_keypoints" in g:  # absent from files of an older posepipe (test_sets.select says so)
            out["has_keypoints"] = g["has_keypoints"][()].astype(bool)
        if "viewpoint_annotated" in g:  # ObjectNet3D's: a viewpoint in the record (fine or coarse angles)
            out["viewpoint_annotated"] = g["viewpoint_annotated"][()].astype(bool)
        out["root"] = recorded_root(path, fh, must_exist=False)
        out["protocol"] = _protocol(fh.attrs.get("splits"))
        out["dataset"] = dataset_record(fh.attrs)
    out["count"] = len(out["class"])
    return out


def dataset_record(attrs) -> dict:
    """``metrics.json``'s ``dataset`` and ``dataset_classes`` from ``annotations.h5``'s root
    attributes; empty for Pascal3D+ (its files name no data set)."""
    carried = carried_attrs(attrs)
    out: dict = {}
    if DATASET_ATTR in carried:
        out["dataset"] = carried[DATASET_ATTR]
    if DATASET_CLASSES_ATTR in carried:
        out["dataset_classes"] = list(dataset_classes(attrs))
    return out


def _protocol(text) -> dict | None:
    """The prepare protocol recorded in ``annotations.h5`` (attribute ``splits``: JSON of
    ``{split: [source, ...]}``), None when absent or unreadable."""
    if text is None:
        return None
    try:
        protocol = json.loads(text if isinstance(text, str) else bytes(text).decode())
    except (TypeError, ValueError):
        return None
    return protocol if isinstance(protocol, dict) else None


def gt_from_annotations(objects: dict, rows: np.ndarray) -> dict:
    if "azimuth" not in objects:
        raise InputError("annotations.h5 objects lack the angles azimuth, elevation, theta")
    both = so3.angles_to_both(objects["azimuth"][rows], objects["elevation"][rows], objects["theta"][rows])
    if "rotation" in objects:
        both["rotation"] = objects["rotation"][rows]
    return both


def read_crops(path: Path, split: str) -> dict:
    """The crops of ``split`` in ``crops.h5``: their file ``rows``, ``object``, ``class`` and true poses."""
    with C.open_input(path, "crops", require=("images", "object", "class", "split", "rotation")) as fh:
        splits = np.asarray(read_strings(fh["split"]), dtype=object)
        rows = np.flatnonzero(splits == split)
        out = {"rows": rows, "object": fh["object"][()][rows].astype(np.int64),
               "class": np.asarray(read_strings(fh["class"]), dtype=object)[rows],
               "rotation": fh["rotation"][()][rows].astype(np.float64)}
        for name in ("rotation_paper", *ANGLE_KEYS):
            if name in fh:
                out[name] = fh[name][()][rows].astype(np.float64)
    if "rotation_paper" not in out:
        out["rotation_paper"] = so3.rotations_in_both(out["rotation"], "camera")["rotation_paper"]
    if "azimuth" not in out:
        both = so3.rotations_in_both(out["rotation"], "camera")
        out.update({k: both[k] for k in ANGLE_KEYS})
    return out


def _rotation_checked(rot: np.ndarray, path: Path, where: str) -> np.ndarray:
    rot = np.asarray(rot, dtype=np.float64)
    if rot.ndim != 3 or rot.shape[1:] != (3, 3):
        raise InputError(f"{where}rotation has shape {rot.shape}, expected N x 3 x 3", path=path)
    finite = np.isfinite(rot).all(axis=(1, 2))
    eye = np.swapaxes(rot, 1, 2) @ rot
    bad = finite & ((np.abs(eye - np.eye(3)).max(axis=(1, 2)) > 1e-3) | (np.linalg.det(rot) < 0))
    if bad.any():
        raise InputError(f"{where}rotation row {int(np.flatnonzero(bad)[0])} is not a rotation matrix "
                         "(R^T R != I or det < 0)", path=path)
    return rot


def _read_prediction_group(group, path: Path, where: str, n: int) -> dict:
    if "rotation" in group:
        rot = _rotation_checked(group["rotation"][()], path, where)
        if len(rot) != n:
            raise InputError(f"{where}rotation has {len(rot)} rows but object has {n}", path=path)
        return so3.rotations_in_both(rot, "camera")
    if all(k in group for k in ANGLE_KEYS):
        angles = [np.asarray(group[k][()], dtype=np.float64).ravel() for k in ANGLE_KEYS]
        if any(len(a) != n for a in angles):
            raise InputError(f"{where}azimuth, elevation, theta must each have {n} rows", path=path)
        return so3.angles_to_both(*angles)
    raise InputError(f"{where}needs a dataset 'rotation' (N x 3 x 3, camera convention) or 'azimuth', "
                     "'elevation', 'theta' (degrees)", path=path)


def read_prediction_file(path: Path, n_objects: int) -> tuple[np.ndarray, list[dict]]:
    try:
        fh = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"cannot read predictions as HDF5: {exc}", path=path) from None
    with fh:
        if "object" not in fh:
            raise InputError("lacks the dataset 'object' (rows of annotations.h5)", path=path)
        obj = np.asarray(fh["object"][()])
        if obj.ndim != 1 or not np.issubdtype(obj.dtype, np.integer):
            raise InputError(f"'object' must be a 1-D integer dataset, got {obj.dtype} {obj.shape}", path=path)
        obj = obj.astype(np.int64)
        if obj.size and (obj.min() < 0 or obj.max() >= n_objects):
            raise InputError(f"'object' holds rows outside annotations.h5 (0..{n_objects - 1})", path=path)
        if len(np.unique(obj)) != len(obj):
            raise InputError("'object' lists an object more than once", path=path)
        trial_groups = sorted((int(k[6:]), k) for k in fh if k.startswith("trial-") and k[6:].isdigit())
        if "rotation" in fh or "azimuth" in fh:
            trials = [_read_prediction_group(fh, path, "", len(obj))]
        elif trial_groups:
            trials = [_read_prediction_group(fh[k], path, f"{k}/", len(obj)) for _, k in trial_groups]
        else:
            trials = [_read_prediction_group(fh, path, "", len(obj))]
    return obj, trials


# --------------------------------------------------------------------------- metrics

def _score(errors_per_trial: list[np.ndarray], classes) -> dict:
    trials = [M.class_metrics(e, classes) for e in errors_per_trial]
    agg = M.aggregate_trials(trials)
    return {"trials": trials, "per_class": agg["per_class"], "mean": agg["mean"]}


def _errors(pred: dict, truth: dict, convention: str, error: str) -> np.ndarray:
    key = rotation_key(convention)
    return M.rotation_errors_deg(pred[key], truth[key], error)


# --------------------------------------------------------------------------- detections

def _crop_image_boxes(item) -> np.ndarray:
    """Cut the boxes of one image: ``(path, boxes (k, 4) 1-based, size, mode, expected (w, h) or None)``."""
    from posepipe.geometry.crops import crop_image
    from posepipe.io.images import read_image_rgb

    path, boxes, size, mode, expected = item
    image = read_image_rgb(path, expected_size=expected)
    return np.stack([crop_image(image, b, size, mode) for b in boxes])


def _detection_poses(config: EvaluateConfig, paths, runner, predictors, det, match, gt,
                     objects) -> list[dict] | None:
    """Predicted poses of every detection row per trial (NaN where not predicted), or None."""
    m = len(det)
    if predictors:
        if objects["root"] is None:
            raise InputError("annotations.h5 has no attribute 'root' (the dataset folder)", path=paths["annotations"])
        recorded_root(paths["annotations"])  # one line naming the root when it is gone
        tp = np.flatnonzero(match.true_positive)
        obj_rows = gt.object[match.gt[tp]]
        # group the true positives by source image, in first-seen order (deterministic)
        by_image: dict[str, list[int]] = {}
        for pos, row in zip(tp, obj_rows):
            by_image.setdefault(str(objects["image"][row]), []).append(int(pos))
        size = int(predictors[0].image_size)
        mode = config.detections.crop_mode
        items, members = [], []
        for image, positions in by_image.items():
            row = gt.object[match.gt[positions[0]]]
            expected = None
            if "width" in objects and "height" in objects and np.isfinite(objects["width"][row]):
                expected = (int(objects["width"][row]), int(objects["height"][row]))
            items.append((str(objects["root"] / image), det.bbox[positions], size, mode, expected))
            members.append(np.asarray(positions))
        crops = runner.map(_crop_image_boxes, items, desc="cropping detections", unit="image")
        batches = ((positions, images, [str(c) for c in det.cls[positions]])
                   for images, positions in zip(crops, members))
        return [dict(b.data) for b in predict_all(predictors, batches, config.batch_size, m)]
    if det.has_pose:
        return [so3.angles_to_both(det.azimuth, det.elevation, det.theta)]
    return None


def _score_detections(bins: list[int], det, match, gt, objects, poses, scored_rows, conventions,
                      det_rank=None, error: str = M.GEODESIC) -> dict:
    """Per convention: each trial's per-class AP, ARP_pi/6, AVP_<k> (``bins``), %Detected,
    %Correct and MedErr, their class means, and the aggregate over trials."""
    gt_truth = gt_from_annotations(objects, gt.object)
    gt_fine = objects["has_viewpoint"][gt.object]
    scored_gt = _scored_ground_truth(gt, objects, scored_rows)
    scored_cls = objects["class"][scored_rows]
    classes = class_order(det.classes)
    out = {}
    for convention in conventions:
        trials = []
        for pose in (poses or [None]):
            errors, correct = _detection_errors(pose, rotation_key(convention), bins, det, match, gt_truth, gt_fine,
                                                error)
            per_class = {cls: _detection_class_entry(cls, det, match, gt, errors, correct, scored_gt[scored_cls == cls],
                                                     pose is not None, det_rank)
                         for cls in classes}
            names = ["AP"] + list(correct) + ["%Detected", "%Correct", "MedErr"]
            trials.append({"per_class": per_class, "mean": _class_means(per_class, classes, names)})
        out[convention] = _detection_trials(trials, classes)
    return out


def _scored_ground_truth(gt, objects, scored_rows) -> np.ndarray:
    """The ground-truth index of each scored object (ground-truth-box evaluation), matched by
    (image, class, box); -1 where none."""
    key_to_gt = {(gt.image[i], gt.cls[i], tuple(gt.bbox[i].tolist())): i for i in range(len(gt.object))}
    stems = np.asarray([Path(p).stem for p in objects["image"]], dtype=object)
    return np.asarray([key_to_gt.get((stems[r], objects["class"][r], tuple(objects["bbox"][r].tolist())), -1)
                       for r in scored_rows], dtype=np.int64)


def _detection_errors(pose, key: str, bins: list[int], det, match, gt_truth, gt_fine,
                      error: str = M.GEODESIC) -> tuple[np.ndarray, dict]:
    """Each detection's error (degrees, by the evaluator ``error``; NaN but for true positives
    on fine viewpoints) against its ground truth's ``key`` rotation, and the flags of each
    viewpoint metric (none without poses)."""
    errors = np.full(len(det), np.nan)
    correct: dict[str, np.ndarray] = {}
    if pose is None:
        return errors, correct
    idx = np.flatnonzero(match.true_positive)
    truth = gt_truth[key][match.gt[idx]]
    errors[idx] = M.rotation_errors_deg(pose[key][idx], truth, error)
    errors[idx] = np.where(gt_fine[match.gt[idx]], errors[idx], np.nan)
    correct["ARP_pi/6"] = np.nan_to_num(errors, nan=np.inf) < M.ACC_THRESHOLD_DEG
    gt_bins = {k: M.azimuth_bins(gt_truth["azimuth"], k) for k in bins}
    for k in bins:
        pred_bins = M.azimuth_bins(pose["azimuth"], k)
        flags = np.zeros(len(det), dtype=bool)
        flags[idx] = (pred_bins[idx] == gt_bins[k][match.gt[idx]]) & (pred_bins[idx] >= 0)
        correct[f"AVP_{k}"] = flags
    return errors, correct


def _detection_class_entry(cls: str, det, match, gt, errors: np.ndarray, correct: dict, scored: np.ndarray,
                           has_pose: bool, det_rank) -> dict:
    """One class's detection metrics; ``scored``: the ground-truth indices of its scored objects."""
    tp = match.true_positive
    sel = det.cls == cls
    entry = detmod.detection_curves(det.score[sel], tp[sel], gt.count(cls), {k: v[sel] for k, v in correct.items()},
                                    image_rank=None if det_rank is None else det_rank[sel])
    # scored objects of this class that a true positive took, and their errors
    taken = {int(g): float(e) for g, e in zip(match.gt[sel & tp], errors[sel & tp])}
    detected = [taken[g] for g in scored if g >= 0 and g in taken]
    entry["%Detected"] = float(len(detected) / len(scored)) if len(scored) else None
    if has_pose and detected:
        s = M.summarize_errors(detected)
        entry["%Correct"], entry["MedErr"] = s[M.ACC], s[M.MEDERR]
    else:
        entry["%Correct"], entry["MedErr"] = None, None
    entry["n_ground_truth"] = gt.count(cls)
    entry["n_detections"] = int(sel.sum())
    return {k: (detmod.finite_or_none(v) if isinstance(v, float) else v) for k, v in entry.items()}


def _class_means(per_class: dict, classes: list[str], names: list[str]) -> dict:
    mean = {}
    for name in names:
        vals = [per_class[c][name] for c in classes if per_class[c][name] is not None]
        mean[name] = float(np.mean(vals)) if vals else None
    return mean


def _detection_trials(trials: list[dict], classes: list[str]) -> dict:
    """The trials of one convention and their aggregate (mean and std over trials)."""
    names = list(trials[0]["mean"])
    agg = M.aggregate_trials(trials, metrics=names) if classes else {"per_class": {}, "mean": {}}
    for cls, entry in agg["per_class"].items():
        entry.pop("n", None)
        for count in ("n_ground_truth", "n_detections"):
            entry[count] = trials[0]["per_class"][cls][count]
    return {"trials": trials, "per_class": agg["per_class"], "mean": agg["mean"], "metrics": names}


def default_scored_rows(objects: dict, split: str) -> np.ndarray:
    """The objects ``%Detected`` counts without a test-set filter (``all-crops`` and no pose
    evaluation): the split's fine, untruncated, unoccluded, not difficult ones."""
    return np.flatnonzero((objects["split"] == split) & objects["has_viewpoint"] & ~objects["truncated"]
                          & ~objects["occluded"] & ~objects["difficult"])


def evaluate_detections(config: EvaluateConfig, paths: dict, objects: dict, runner, log: Callable[[str], None],
                        predictors=(), scored_rows: np.ndarray | None = None) -> DetectionEvaluation:
    """Score the detected boxes of ``paths["detections"]`` (``config.detections``) on ``config.split``.

    Poses: predicted by ``predictors`` (a run's, on the boxes cut from the source images) when
    given, else the detections file's own, else none (AP only). ``scored_rows``: the objects of
    the ground-truth-box evaluation (``%Detected`` counts them); default the split's fine,
    unoccluded, untruncated, not difficult objects (the stage passes those of its test set).
    """
    spec, split = config.detections, config.split
    if scored_rows is None:
        scored_rows = default_scored_rows(objects, split)
    image_ids = None
    listed = paths.get("image_list")
    if spec.format != "csv" and listed is None:
        raise InputError(f"the {spec.format} format needs the image list (val.txt)",
                         hint="set detections.image_list or --image-list")
    if listed is not None:  # also ranks equal scores across images, as the toolkit does
        image_ids = detmod.read_image_list(listed)
    det = detmod.read_detections(paths["detections"], spec.format, image_ids)
    det_rank = detmod.image_ranks(det.image, image_ids)
    in_split = np.flatnonzero(objects["split"] == split)
    stems = np.asarray([Path(p).stem for p in objects["image"][in_split]], dtype=object)
    gt = detmod.ground_truth(stems, objects["class"][in_split], objects["bbox"][in_split],
                             objects["difficult"][in_split], in_split, prefer=objects["has_viewpoint"][in_split])
    match = detmod.match_detections(det, gt, spec.iou)
    poses = _detection_poses(config, paths, runner, list(predictors), det, match, gt, objects)
    if poses is None:
        log("detections carry no poses and no RUN predicts them: AP only")
    section = {"format": spec.format, "path": str(paths["detections"]), "iou": spec.iou,
               "detections": len(det), "true_positives": int(match.true_positive.sum()),
               "ground_truth": {c: gt.count(c) for c in class_order(det.classes)},
               "per_convention": _score_detections(list(spec.avp_bins), det, match, gt, objects, poses, scored_rows,
                                                   config.conventions, det_rank, config.error)}
    return DetectionEvaluation(section, det, match, gt, poses)


# --------------------------------------------------------------------------- ObjectNet3D toolbox detections

TOOLBOX_METRICS = ("AP", "AP_view", "AVP", "AVS")


def _listed_images(objects: dict, split: str) -> list[str]:
    """The image ids of the list file the prepare protocol names as split ``split`` (``test``:
    ``Image_sets/val.txt``) where it is one list and exists under the recorded root, else none:
    images without objects of the prepared classes are images the toolbox evaluates too."""
    from posepipe.objectnet3d.layout import read_id_list

    listed = str((objects.get("protocol") or {}).get(split, ""))
    root = objects.get("root")
    if root is None or not listed.startswith("Image_sets/") or " " in listed:
        return []
    path = Path(root) / listed
    return read_id_list(path) if path.is_file() else []


def toolbox_truth(objects: dict, split: str) -> dict[str, list]:
    """Every image of split ``split`` -> its objects as the toolbox reads them
    (:class:`posepipe.evaluation.objectnet3d.TruthObject`, in annotations.h5 order: the records'
    order): every object counts (no flag is read), its viewpoint where the record has one
    (``viewpoint_annotated``: fine or coarse angles), else None."""
    from posepipe.evaluation.objectnet3d import TruthObject

    rows = np.flatnonzero(objects["split"] == split)
    annotated = objects.get("viewpoint_annotated", objects["has_viewpoint"])
    truth: dict[str, list] = {image: [] for image in _listed_images(objects, split)}
    for r in rows:
        view = None
        if annotated[r]:
            view = (float(objects["azimuth"][r]), float(objects["elevation"][r]), float(objects["theta"][r]))
        truth.setdefault(Path(str(objects["image"][r])).stem, []).append(
            TruthObject(str(objects["class"][r]), tuple(float(v) for v in objects["bbox"][r]), view))
    return truth


def _toolbox_candidates(det, truth: dict, iou: float) -> np.ndarray:
    """The detections that overlap an object of their class in their image by at least ``iou``:
    every detection the toolbox can count as a true positive (the ones a run predicts)."""
    keep = np.zeros(len(det), dtype=bool)
    for k in range(len(det)):
        boxes = [o.bbox for o in truth.get(str(det.image[k]), ()) if o.cls == det.cls[k]]
        if boxes:
            keep[k] = float(np.max(detmod.box_overlap(np.asarray(boxes), det.bbox[k]))) >= iou
    return keep


def _toolbox_poses(config: EvaluateConfig, paths, runner, predictors, det, truth, objects) -> list[dict]:
    """Per trial the predicted poses of every detection row (NaN where not predicted): a run's
    predictors on the boxes cut from the source images (the candidates of true positives), else
    the file's own angles."""
    if not predictors:
        return [so3.angles_to_both(det.azimuth, det.elevation, det.theta)]
    if objects["root"] is None:
        raise InputError("annotations.h5 has no attribute 'root' (the dataset folder)", path=paths["annotations"])
    recorded_root(paths["annotations"])  # one line naming the root when it is gone
    from posepipe.objectnet3d.layout import image_path

    candidates = np.flatnonzero(_toolbox_candidates(det, truth, config.detections.iou))
    sizes = {}
    for r in np.flatnonzero(objects["split"] == config.split):
        stem = Path(str(objects["image"][r])).stem
        if stem not in sizes and "width" in objects and np.isfinite(objects["width"][r]):
            sizes[stem] = (str(objects["image"][r]), (int(objects["width"][r]), int(objects["height"][r])))
    by_image: dict[str, list[int]] = {}
    for pos in candidates:
        by_image.setdefault(str(det.image[pos]), []).append(int(pos))
    size = int(predictors[0].image_size)
    items, members = [], []
    for image, positions in by_image.items():
        rel, expected = sizes.get(image, (image_path(image), None))
        items.append((str(objects["root"] / rel), det.bbox[positions], size, config.detections.crop_mode, expected))
        members.append(np.asarray(positions))
    crops = runner.map(_crop_image_boxes, items, desc="cropping detections", unit="image")
    batches = ((positions, images, [str(c) for c in det.cls[positions]]) for images, positions in zip(crops, members))
    return [dict(b.data) for b in predict_all(predictors, batches, config.batch_size, len(det))]


def _toolbox_trial(truth: dict, det, pose: dict, iou: float) -> dict:
    """One trial's toolbox scores per class of ``det.classes`` and their mean (None for NaN)."""
    from posepipe.evaluation.objectnet3d import ClassDetections, toolbox_scores

    angles = np.stack([pose[k] for k in ANGLE_KEYS], axis=1)
    by_class = {}
    for cls in det.classes:
        sel = np.flatnonzero(det.cls == cls)
        by_class[cls] = ClassDetections([str(v) for v in det.image[sel]], det.bbox[sel], det.score[sel], angles[sel])
    scores = toolbox_scores(truth, det.classes, by_class, iou)
    per_class = {c: {k: (detmod.finite_or_none(v) if isinstance(v, float) else v) for k, v in e.items()}
                 for c, e in scores["per_class"].items()}
    return {"per_class": per_class, "mean": {m: detmod.finite_or_none(v) for m, v in scores["mean"].items()}}


def _classes_predicted(det: detmod.Detections, known: set[str], log: Callable[[str], None]) -> detmod.Detections:
    """``det`` without the classes the run does not predict (their viewpoints cannot be scored)."""
    skipped = [c for c in det.classes if c not in known]
    if not skipped:
        return det
    log(f"the run does not predict {', '.join(skipped)}: its detections are not scored")
    keep = np.isin(det.cls, sorted(known))
    return detmod.Detections(image=det.image[keep], cls=det.cls[keep], bbox=det.bbox[keep], score=det.score[keep],
                             classes=[c for c in det.classes if c in known], azimuth=det.azimuth[keep],
                             elevation=det.elevation[keep], theta=det.theta[keep])


def evaluate_toolbox_detections(config: EvaluateConfig, paths: dict, objects: dict, runner,
                                log: Callable[[str], None], predictors=()) -> DetectionEvaluation:
    """Score the ObjectNet3D toolbox's detection results ``paths["detections"]``
    (:mod:`posepipe.objectnet3d.detections`) on ``config.split`` as its
    ``VOCevaldetview_validation.m`` does (:mod:`posepipe.evaluation.objectnet3d`: AP, AP_view,
    AVP, AVS per class, their mean), with the poses of a run's ``predictors`` on the detected
    boxes when given, else with the file's own viewpoints. The toolbox's rotation is the camera
    convention's: the section has that convention alone."""
    from posepipe.objectnet3d.detections import FORMAT, read_toolbox_detections

    path = Path(paths["detections"])
    known = class_order(set(objects["class"].tolist()), tuple(objects.get("dataset", {}).get("dataset_classes", ())))
    det = read_toolbox_detections(path, known)
    absent = [c for c in known if c not in det.classes]
    if absent:
        log(f"no detections file for {', '.join(absent)}: not evaluated")
    if predictors:
        det = _classes_predicted(det, _known_classes(list(predictors)), log)
    truth = toolbox_truth(objects, config.split)
    unknown = sorted(set(det.image.tolist()) - set(truth))
    if unknown:
        cls = str(det.cls[int(np.flatnonzero(det.image == unknown[0])[0])])
        raise InputError(f"{len(unknown)} detected image(s) are not images of split {config.split!r}, the first "
                         f"{unknown[0]!r}", path=path / f"detections_{cls}.txt" if path.is_dir() else path,
                         hint="image ids of Image_sets/val.txt without .JPEG (the toolbox's evaluation list)")
    poses = _toolbox_poses(config, paths, runner, list(predictors), det, truth, objects)
    iou = config.detections.iou
    trials = [_toolbox_trial(truth, det, pose, iou) for pose in poses]
    classes = list(det.classes)
    agg = M.aggregate_trials(trials, metrics=TOOLBOX_METRICS) if classes else {"per_class": {}, "mean": {}}
    for cls, entry in agg["per_class"].items():
        entry.pop("n", None)
        for count in ("objects", "objects_with_viewpoint"):
            entry[count] = trials[0]["per_class"][cls][count]
        entry["n_detections"] = trials[0]["per_class"][cls]["detections"]
    in_split = np.flatnonzero(objects["split"] == config.split)
    stems = np.asarray([Path(p).stem for p in objects["image"][in_split]], dtype=object)
    gt = detmod.ground_truth(stems, objects["class"][in_split], objects["bbox"][in_split],
                             np.zeros(len(in_split), dtype=bool), in_split)
    match = detmod.match_detections(det, gt, iou)
    section = {"format": FORMAT, "path": str(path), "iou": iou, "detections": len(det),
               "poses": "run" if predictors else "file",
               "true_positives": int(match.true_positive.sum()),
               "ground_truth": {c: agg["per_class"][c]["objects"] for c in classes},
               "per_convention": {"camera": {"trials": trials, "per_class": agg["per_class"], "mean": agg["mean"],
                                             "metrics": list(TOOLBOX_METRICS)}}}
    return DetectionEvaluation(section, det, match, gt, poses)


# --------------------------------------------------------------------------- writing

def write_predictions(path: Path, name: str, split: str, rows, classes, truth, trials,
                      detection: DetectionEvaluation | None, test_set: str, error: str) -> None:
    """``predictions.h5`` (schema in ``stages/evaluate.py``); ``error``: the evaluator of its
    ``error`` datasets."""
    with h5py.File(path, "w") as fh:
        fh.attrs["name"] = name
        fh.attrs["split"] = split
        fh.attrs["trials"] = len(trials)
        fh.attrs["test_set"] = test_set
        fh.attrs["error"] = error
        fh.create_dataset("object", data=np.asarray(rows, dtype=np.int64))
        write_strings(fh, "class", [str(c) for c in classes])
        for key in ANGLE_KEYS:
            fh.create_dataset(f"true_{key}", data=np.asarray(truth[key], dtype=np.float64))
        for t, trial in enumerate(trials):
            g = fh.create_group(f"trial-{t}")
            for key in POSE_KEYS:
                g.create_dataset(key, data=np.asarray(trial[key], dtype=np.float64))
            for convention in conventions_of("both"):
                g.create_dataset(error_key(convention), data=trial[error_key(convention)])
            if trial.get("probabilities") is not None:
                g.create_dataset("probabilities", data=trial["probabilities"], compression="gzip", compression_opts=1)
        if detection is not None:
            det, match, gt, poses = detection.detections, detection.match, detection.ground_truth, detection.poses
            d = fh.create_group("detections")
            write_strings(d, "image", [str(v) for v in det.image])
            write_strings(d, "class", [str(v) for v in det.cls])
            d.create_dataset("bbox", data=det.bbox)
            d.create_dataset("score", data=det.score)
            d.create_dataset("object", data=np.where(match.gt >= 0, gt.object[np.maximum(match.gt, 0)], -1))
            d.create_dataset("iou", data=match.iou)
            for t, pose in enumerate(poses or []):
                g = fh.require_group(f"trial-{t}").create_group("detections")
                for key in ("rotation", *ANGLE_KEYS):
                    g.create_dataset(key, data=np.asarray(pose[key], dtype=np.float64))


@dataclass
class EvaluatedPredictions:
    """An evaluation's own ``predictions.h5`` read back (schema in ``stages/evaluate.py``) for the
    report: the objects, their classes and true angles, and each trial's poses and errors, without
    the probabilities and the detections.

    ``truth`` (``true_azimuth``, ...) and each dict of ``trials`` (``rotation``, ``error``, ...) hold
    only the datasets the file has; ``trials`` in the order of their index.

    Convention: as written by :func:`write_predictions` (camera rotations, angles and errors in
        degrees).
    """

    object: np.ndarray  # int64, rows of annotations.h5
    classes: np.ndarray  # str
    truth: dict[str, np.ndarray]
    trials: list[dict[str, np.ndarray]]

    def per_trial(self, key: str) -> list[np.ndarray]:
        """``key`` of every trial that has it."""
        return [t[key] for t in self.trials if key in t]


def read_evaluated_predictions(path: Path) -> EvaluatedPredictions:
    """Read ``path`` once for every table and figure of the report; raises ``OSError`` for an
    unreadable file and ``KeyError`` for one without ``object`` or ``class``."""
    with h5py.File(path, "r") as fh:
        names = sorted((k for k in fh if k.startswith("trial-") and k[6:].isdigit()), key=lambda k: int(k[6:]))
        trials = [{k: fh[name][k][()] for k in TRIAL_KEYS if k in fh[name]} for name in names]
        truth = {f"true_{k}": fh[f"true_{k}"][()] for k in ANGLE_KEYS if f"true_{k}" in fh}
        return EvaluatedPredictions(object=fh["object"][()].astype(np.int64),
                                    classes=np.asarray(read_strings(fh["class"]), dtype=str),
                                    truth=truth, trials=trials)


def json_safe(node):
    if isinstance(node, dict):
        return {str(k): json_safe(v) for k, v in node.items()}
    if isinstance(node, (list, tuple)):
        return [json_safe(v) for v in node]
    if isinstance(node, (np.floating, float)):
        return None if not math.isfinite(float(node)) else float(node)
    if isinstance(node, np.integer):
        return int(node)
    if isinstance(node, np.bool_):
        return bool(node)
    return node


# --------------------------------------------------------------------------- the pose sources

def _score_trials(trials: list[dict], truth: dict, classes, conventions: list[str], error: str) -> dict:
    for trial in trials:
        for convention in conventions_of("both"):
            trial[error_key(convention)] = _errors(trial, truth, convention, error)
    return {c: _score([t[error_key(c)] for t in trials], classes) for c in conventions}


def symmetric_section(trials: list[dict], truth: dict, classes, conventions: list[str], error: str) -> dict | None:
    """``metrics.json``'s ``symmetric``: the symmetry of each class of ``classes`` that has one
    (:mod:`posepipe.evaluation.symmetry`'s table, its source) and, per convention, each trial's
    and the aggregate's MedErr and Acc_pi/6 of those classes by the symmetry-aware error, and
    the mean over every class with the symmetric ones scored so; None when no class has a symmetry."""
    names = Y.symmetric_classes(classes)
    if not names:
        return None
    metrics = {}
    for convention in conventions:
        key = rotation_key(convention)
        scored = _score([Y.symmetric_errors_deg(t[key], truth[key], classes, error) for t in trials], classes)
        trial_blocks = [{"per_class": {n: t["per_class"][n] for n in names}, "mean": t["mean"]}
                        for t in scored["trials"]]
        metrics[convention] = {"trials": trial_blocks, "per_class": {n: scored["per_class"][n] for n in names},
                               "mean": scored["mean"]}
    return {"table": Y.TABLE_PATH, "classes": {n: Y.symmetry_of(n).record() for n in names}, "metrics": metrics}


@dataclass
class _CropSource:
    """Crops of one crops-format file to predict: its ``file_rows`` (increasing), their
    ``classes`` and the ``positions`` of the evaluation's rows they fill."""

    path: Path
    file_rows: np.ndarray
    classes: np.ndarray
    positions: np.ndarray


def _known_classes(predictors) -> set[str]:
    known = set(predictors[0].classes)
    for p in predictors[1:]:
        known &= set(p.classes)
    return known


def evaluate_run(config: EvaluateConfig, paths: dict, objects: dict, load_predictor: Callable,
                 log: Callable[[str], None], cut: Callable[[np.ndarray], Path] | None = None) -> PoseEvaluation:
    """Predict the crops of test set ``config.test_set`` on ``config.split`` with every trial of
    the run ``paths["run"]`` (its ``run.json``) on ``config.device`` and score them against the
    crops' own rotations in ``config.conventions`` by the evaluator ``config.error``.

    The crops come from ``paths["crops"]``; objects of the test set that it lacks (crop cuts
    neither truncated nor occluded objects by default) come from ``cut(rows)``, a crops-format
    file of those annotation rows (:func:`cut_crops`). ``objects``: :func:`read_objects` of the
    annotations. ``load_predictor(trial_dir, device)`` gives each trial's predictor; classes
    some trial does not know are left out (``skipped_classes``).
    """
    split, spec = config.split, T.named(config.test_set)
    run_dir = Path(paths["run"]).parent
    info = run_info(run_dir)
    dirs = trial_dirs(run_dir)
    if not dirs:
        raise InputError("run has no trial-<i>/ folders", path=run_dir,
                         hint=f"train it with `{C.producer_command('runs')}`")
    predictors = [load_predictor(d, config.device) for d in dirs]
    crops = read_crops(paths["crops"], split)
    if not spec.is_filter and not len(crops["rows"]):
        raise InputError(f"no crops of split {split!r}", path=paths["crops"],
                         hint="check --split and the crop protocol")
    known = _known_classes(predictors)
    if spec.is_filter:
        wanted = T.select(spec, objects, split)
        if not len(wanted):
            raise InputError(f"test set {spec.name} has no objects in split {split!r}", path=paths["annotations"])
        wanted_classes = objects["class"][wanted]
        in_set = np.isin(crops["object"], wanted)
    else:
        wanted, wanted_classes, in_set = crops["object"], crops["class"], np.ones(len(crops["rows"]), bool)
    skipped = class_order(set(wanted_classes.tolist()) - known)
    if skipped:
        log(f"the run does not predict {', '.join(skipped)}: left out")
    keep = in_set & np.isin(crops["class"], sorted(known))
    missing = np.setdiff1d(wanted, crops["object"]) if spec.is_filter else np.zeros(0, np.int64)
    missing = missing[np.isin(objects["class"][missing], sorted(known))] if len(missing) else missing
    if not keep.any() and not len(missing):
        raise InputError("the run predicts none of the classes of the crops", path=run_dir)
    parts = [(paths["crops"], crops, keep)]
    if len(missing):
        if cut is None:
            raise InputError(f"crops.h5 lacks {len(missing)} objects of test set {spec.name}", path=paths["crops"],
                             hint="cut them with `posepipe evaluate`, which needs the dataset's images")
        log(f"crops.h5 lacks {len(missing)} objects of test set {spec.name}: cut from the source images")
        cut_path = cut(missing)
        extra = read_crops(cut_path, split)
        parts.append((cut_path, extra, np.ones(len(extra["rows"]), bool)))
    return _predict_and_score(config, parts, predictors, skipped, info)


def _predict_and_score(config: EvaluateConfig, parts: list, predictors, skipped: list[str],
                       info: dict | None) -> PoseEvaluation:
    """Predict the kept crops of ``parts`` (``(path, read_crops(...), keep)``), in the order of
    their annotation rows, and score them."""
    objects_of = np.concatenate([crops["object"][keep] for _, crops, keep in parts])
    order = np.argsort(objects_of, kind="stable")
    position = np.empty(len(order), np.int64)
    position[order] = np.arange(len(order))
    sources, truth_parts, start = [], [], 0
    for path, crops, keep in parts:
        k = int(keep.sum())
        sources.append(_CropSource(Path(path), crops["rows"][keep], crops["class"][keep], position[start:start + k]))
        truth_parts.append({key: crops[key][keep] for key in POSE_KEYS + ("object", "class")})
        start += k
    merged = {key: np.concatenate([t[key] for t in truth_parts])[order] for key in truth_parts[0]}
    buffers = _predict_crops(predictors, sources, config.batch_size, len(order))
    rows, classes = merged["object"], merged["class"]
    truth = {k: merged[k] for k in POSE_KEYS}
    trials = [dict(buf.data, probabilities=buf.probabilities) for buf in buffers]
    metrics = _score_trials(trials, truth, classes, config.conventions, config.error)
    symmetric = symmetric_section(trials, truth, classes, config.conventions, config.error)
    return PoseEvaluation("run", rows, classes, truth, trials, metrics, skipped, info, predictors, symmetric=symmetric)


def _predict_crops(predictors, sources: list[_CropSource], batch_size: int, n: int) -> list[TrialPredictions]:
    chunk = max(1, batch_size) * 4

    def batches(bar):
        for source in sources:
            with h5py.File(source.path, "r") as fh:
                images_ds = fh["images"]
                for start in range(0, len(source.file_rows), chunk):
                    idx = np.arange(start, min(len(source.file_rows), start + chunk))
                    images = images_ds[source.file_rows[idx]]  # rows are increasing: h5py fancy indexing
                    yield source.positions[idx], images, [str(c) for c in source.classes[idx]]
                    bar.update(len(idx))

    with progress(total=n, desc="predicting", unit="crop") as bar:
        return predict_all(predictors, batches(bar), batch_size, n)


def cut_crops(annotations: Path, rows: np.ndarray, out: Path, root: Path | None, settings, clip_boxes: bool,
              focal_pixels: float, runner) -> Path:
    """Cut the objects ``rows`` of ``annotations`` from the source images under ``root`` with
    the crop ``settings`` (:class:`posepipe.pascal3d.crops.CropSettings`: those ``crops.h5`` was
    cut with), ``clip_boxes`` and ``focal_pixels`` as the crop stage does, into the crops-format
    file ``out``, and return ``out``."""
    from posepipe.pascal3d import crops as cropping

    if root is None:
        raise InputError("annotations.h5 has no attribute 'root' (the dataset folder), so the objects crops.h5 "
                         "lacks cannot be cut", path=annotations)
    recorded_root(annotations)  # one line naming the root when it is gone
    objects = cropping.read_crop_objects(annotations, np.sort(rows), clip_boxes=clip_boxes)
    if settings.mode == "perspective":
        cropping.fill_focal(objects, focal_pixels)
    cropping.cut_crops(objects, Path(root), settings, runner, out, {}, desc="cutting test-set crops")
    return out


def evaluate_predictions(config: EvaluateConfig, paths: dict, objects: dict,
                         log: Callable[[str], None]) -> PoseEvaluation:
    """Score the predictions file ``paths["predictions"]`` against the annotations ``objects``
    (:func:`read_objects`) on the objects of test set ``config.test_set`` of ``config.split``
    (``all-crops``: every predicted object of the split) in ``config.conventions``; predicted
    objects outside the set are left out and counted, and so are objects of the set the file
    does not predict (``unpredicted`` of the record)."""
    split, spec = config.split, T.named(config.test_set)
    path = paths["predictions"]
    obj, file_trials = read_prediction_file(path, objects["count"])
    in_split = objects["split"][obj] == split
    if not in_split.any():
        raise InputError(f"none of the predicted objects is in split {split!r}", path=path, hint="check --split")
    if (~in_split).any():
        log(f"{int((~in_split).sum())} predicted objects are not in split {split!r}: left out")
    unpredicted = 0
    if spec.is_filter:
        wanted = T.select(spec, objects, split)
        in_set = np.isin(obj, wanted)
        outside = in_split & ~in_set
        if outside.any():
            log(f"{int(outside.sum())} predicted objects of split {split!r} are not in test set {spec.name}: left out")
        in_split &= in_set
        if not in_split.any():
            raise InputError(f"none of the predicted objects is in test set {spec.name}", path=path)
        unpredicted = int(len(np.setdiff1d(wanted, obj)))
        if unpredicted:
            log(f"{unpredicted} objects of test set {spec.name} have no prediction: left out")
    rows = obj[in_split]
    classes = objects["class"][rows]
    truth = gt_from_annotations(objects, rows)
    missing = ~objects["has_viewpoint"][rows]
    if missing.any():
        raise InputError(f"object {int(rows[missing][0])} has no fine viewpoint to compare with", path=path)
    trials = [{k: v[in_split] for k, v in t.items()} for t in file_trials]
    metrics = _score_trials(trials, truth, classes, config.conventions, config.error)
    symmetric = symmetric_section(trials, truth, classes, config.conventions, config.error)
    return PoseEvaluation("predictions", rows, classes, truth, trials, metrics, unpredicted=unpredicted,
                          symmetric=symmetric)


def metrics_record(name: str, config: EvaluateConfig, pose: PoseEvaluation | None,
                   detection: DetectionEvaluation | None, scored_classes=None) -> dict:
    """The ``metrics.json`` document of evaluation ``name`` of ``config`` (JSON-safe:
    :func:`json_safe` before writing): its ``test_set`` record counts the objects scored
    (``scored_classes``: the classes of the objects a detections-only evaluation scores); its
    ``symmetric`` (:func:`symmetric_section`) is there only when a scored class has a symmetry."""
    if pose is None and detection is None:
        raise InputError("nothing to evaluate", hint="give a RUN, --predictions FILE.h5 or --detections PATH")
    n_trials = len(pose.trials) if pose is not None and pose.trials else len(detection.poses or [None])
    classes = pose.classes if pose is not None else (scored_classes if scored_classes is not None else [])
    test_set = T.record(T.named(config.test_set), classes)
    if pose is not None and pose.unpredicted:
        test_set["unpredicted"] = pose.unpredicted
    symmetric = {"symmetric": pose.symmetric} if pose is not None and pose.symmetric is not None else {}
    return {"name": name, "run": config.run or None, "split": config.split,
            "source": pose.source if pose is not None else "detections", "trials": n_trials,
            "conventions": list(config.conventions), "error": config.error, "test_set": test_set,
            "objects": int(len(pose.rows)) if pose is not None else 0,
            "skipped_classes": pose.skipped_classes if pose is not None else [],
            "run_info": pose.run_info if pose is not None else None,
            "metrics": pose.metrics if pose is not None else {},
            "detection": detection.section if detection is not None else None} | symmetric
