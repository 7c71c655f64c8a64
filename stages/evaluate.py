"""``posepipe evaluate [RUN]``: predict and score a run, predictions made elsewhere, or detections.

Reference (inputs, outputs and every stored field): ``docs/evaluate.md``, section
"Reference: `posepipe evaluate`".

Convention: camera and paper (posepipe.geometry), degrees; a predictor's output is in its
    run's convention and converted through the angles (:func:`posepipe.evaluation.metrics.rotations_in_both`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np

from posepipe.pascal3d import detections as detmod
from posepipe.evaluation import metrics as M
from posepipe.core.errors import InputError
from posepipe.io.h5 import read_strings, recorded_root, write_strings
from posepipe.pascal3d.layout import CLASSES, VOC_MAIN
from posepipe.core.progress import progress
from posepipe.io.runs import run_info, trial_dirs
from posepipe.core.tables import fmt_stat, text_table
from posepipe.core.stage import Argument, Check, Option, Stage

CONVENTION_CHOICES = ("camera", "paper", "both")
CROP_MODES = ("stretch", "pad")
# How a trial folder becomes a predictor; tests replace it with a fake (same interface as
# posepipe.training.predict.load_predictor: .image_size, .convention, .classes, .predict(...)).
PREDICTOR_LOADER = None


def _load_predictor(trial_dir: Path, device: str):
    loader = PREDICTOR_LOADER
    if loader is None:
        try:
            from posepipe.training.predict import load_predictor as loader
        except ImportError as exc:
            raise InputError(f"cannot load trained models: posepipe.training.predict is not available ({exc})",
                             path=trial_dir) from None
    return loader(trial_dir, device=device)


def _abs_path(text: str) -> str:
    return str(Path(text).expanduser().absolute()) if text else text


def _conventions(manifest) -> list[str]:
    c = manifest["convention"]
    return ["camera", "paper"] if c == "both" else [c]


def evaluation_name(manifest) -> str:
    if manifest["run"]:
        return manifest["run"]
    if manifest["name"]:
        return manifest["name"]
    for source in (manifest["predictions"], manifest["detections"]["path"]):
        if source:
            return Path(source).stem
    raise InputError("nothing to evaluate", hint="give a RUN, --predictions FILE.h5 or --detections PATH")


def _output(manifest) -> str:
    try:
        name = evaluation_name(manifest)
    except InputError:
        # the default manifest names nothing; _inputs says so (the executor also asks upstream
        # stages for their default output paths, which must not fail)
        return f"evaluations/-/{manifest['split']}"
    if "/" in name or name in ("", ".", ".."):
        raise InputError(f"bad evaluation name {name!r}", hint="a run name under runs/, without slashes")
    return f"evaluations/{name}/{manifest['split']}"


def _dataset_root(annotations: Path) -> Path | None:
    try:
        with h5py.File(annotations, "r") as fh:
            return recorded_root(annotations, fh, must_exist=False)
    except OSError:
        return None


def _image_list_path(manifest, annotations: Path) -> Path | None:
    if manifest["detections"]["image_list"]:
        return Path(manifest["detections"]["image_list"])
    root = _dataset_root(annotations) if annotations.exists() else None
    return None if root is None else root / VOC_MAIN / "val.txt"


def _inputs(manifest, workdir: Path) -> dict[str, Path]:
    workdir = Path(workdir)
    paths = {"annotations": workdir / "annotations.h5"}
    if manifest["run"] and manifest["predictions"]:
        raise InputError("give either a RUN or --predictions, not both")
    if manifest["run"]:
        run_dir = workdir / "runs" / manifest["run"]
        if not run_dir.is_dir():
            runs = sorted(p.name for p in (workdir / "runs").glob("*") if (p / "run.json").exists())
            close = [r for r in runs if r.startswith(manifest["run"] + "-")]
            raise InputError(f"no run {manifest['run']!r} under runs/", path=workdir / "runs",
                             hint=f"did you mean {close[0]!r}?" if len(close) == 1 else
                             (f"runs here: {', '.join(runs)}" if runs else "train one with `posepipe train MODEL`"))
        paths["crops"] = workdir / "crops.h5"
        paths["run"] = run_dir / "run.json"
        for trial in trial_dirs(run_dir):
            paths[f"model-{trial.name}"] = trial / "model.pt"
    elif manifest["predictions"]:
        paths["predictions"] = Path(manifest["predictions"])
    det = manifest["detections"]
    if det["path"]:
        paths["detections"] = Path(det["path"])
        if det["format"] != "csv":
            listed = _image_list_path(manifest, paths["annotations"])
            if listed is not None:
                paths["image_list"] = listed
        if not manifest["run"] and not manifest["predictions"] and (workdir / "crops.h5").exists():
            paths["crops"] = workdir / "crops.h5"
    evaluation_name(manifest)  # nothing to evaluate: say so now
    return paths


def _instances(workdir: Path) -> list[dict]:
    """CLI values of every evaluation in the work directory (for ``posepipe status``)."""
    from posepipe.core.cache import STAMP_FILE
    from posepipe.core.manifest import default_manifest

    defaults, _ = default_manifest(STAGE)
    flat_defaults = _flatten(defaults)
    found = []
    for stamp in sorted(Path(workdir).glob(f"evaluations/*/*/{STAMP_FILE}")):
        try:
            manifest = json.loads(stamp.read_text()).get("manifest", {})
        except (OSError, ValueError):
            continue
        flat = _flatten(manifest)
        values = {k: v for k, v in flat.items() if k in flat_defaults and v != flat_defaults[k]}
        ordered = {k: values.pop(k) for k in ("run",) if k in values}
        ordered.update(sorted(values.items()))
        found.append(ordered)
    return found


def _flatten(node, prefix="") -> dict:
    out = {}
    for key, value in node.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


# --------------------------------------------------------------------------- ground truth

def _read_objects(path: Path) -> dict:
    try:
        fh = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"cannot read annotations: {exc}", path=path, hint="rerun `posepipe prepare pascal3d`") from None
    with fh:
        if "objects" not in fh:
            raise InputError("has no group 'objects'", path=path, hint="rerun `posepipe prepare pascal3d`")
        g = fh["objects"]
        out = {}
        for name in ("class", "split", "image"):
            if name not in g:
                raise InputError(f"objects lack the dataset {name!r}", path=path)
            out[name] = np.asarray(read_strings(g[name]), dtype=object)
        for name in ("bbox", "azimuth", "elevation", "theta", "rotation", "width", "height"):
            if name in g:
                out[name] = g[name][()].astype(np.float64)
        for name in ("difficult", "has_viewpoint", "truncated", "occluded"):
            out[name] = g[name][()].astype(bool) if name in g else np.zeros(len(out["class"]), bool)
        out["root"] = recorded_root(path, fh, must_exist=False)
    out["count"] = len(out["class"])
    if "bbox" not in out:
        raise InputError("objects lack 'bbox'", path=path)
    return out


def _gt_from_annotations(objects: dict, rows: np.ndarray) -> dict:
    if "azimuth" not in objects:
        raise InputError("annotations.h5 objects lack the angles azimuth, elevation, theta")
    both = M.angles_to_both(objects["azimuth"][rows], objects["elevation"][rows], objects["theta"][rows])
    if "rotation" in objects:
        both["rotation"] = objects["rotation"][rows]
    return both


def _read_crops(path: Path, split: str) -> dict:
    try:
        fh = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"cannot read crops: {exc}", path=path, hint="rerun `posepipe crop`") from None
    with fh:
        for name in ("images", "object", "class", "split", "rotation"):
            if name not in fh:
                raise InputError(f"lacks the dataset {name!r}", path=path, hint="rerun `posepipe crop`")
        splits = np.asarray(read_strings(fh["split"]), dtype=object)
        rows = np.flatnonzero(splits == split)
        out = {"rows": rows, "object": fh["object"][()][rows].astype(np.int64),
               "class": np.asarray(read_strings(fh["class"]), dtype=object)[rows],
               "rotation": fh["rotation"][()][rows].astype(np.float64)}
        for name in ("rotation_paper", "azimuth", "elevation", "theta"):
            if name in fh:
                out[name] = fh[name][()][rows].astype(np.float64)
    if "rotation_paper" not in out:
        out["rotation_paper"] = M.rotations_in_both(out["rotation"], "camera")["rotation_paper"]
    if "azimuth" not in out:
        az, el, th = (M.rotations_in_both(out["rotation"], "camera")[k] for k in ("azimuth", "elevation", "theta"))
        out.update(azimuth=az, elevation=el, theta=th)
    return out


# --------------------------------------------------------------------------- predictions

def _resize(images: np.ndarray, size: int) -> np.ndarray:
    import cv2

    if images.shape[1] == size and images.shape[2] == size:
        return images
    interp = cv2.INTER_AREA if images.shape[1] > size else cv2.INTER_LINEAR
    return np.stack([cv2.resize(im, (size, size), interpolation=interp) for im in images])


def _predict_batch(predictor, images: np.ndarray, classes: list[str], batch_size: int) -> dict:
    out = predictor.predict(_resize(images, int(predictor.image_size)), classes, batch_size=batch_size)
    rotation = np.asarray(out["rotation"], dtype=np.float64)
    if rotation.shape != (len(images), 3, 3):
        raise InputError(f"predictor returned rotations of shape {rotation.shape} for {len(images)} images")
    result = M.rotations_in_both(rotation, predictor.convention)
    probs = out.get("probabilities")
    result["probabilities"] = None if probs is None else np.asarray(probs, dtype=np.float32)
    return result


class _TrialBuffer:
    """Per-trial predicted rotations, angles and probabilities for N rows (NaN until filled)."""

    def __init__(self, n: int):
        self.data = {"rotation": np.full((n, 3, 3), np.nan), "rotation_paper": np.full((n, 3, 3), np.nan),
                     "azimuth": np.full(n, np.nan), "elevation": np.full(n, np.nan), "theta": np.full(n, np.nan)}
        self.probabilities = None
        self.n = n

    def put(self, idx: np.ndarray, pred: dict) -> None:
        for key in self.data:
            self.data[key][idx] = pred[key]
        probs = pred.get("probabilities")
        if probs is not None:
            if self.probabilities is None:
                self.probabilities = np.full((self.n, probs.shape[1]), np.nan, dtype=np.float32)
            self.probabilities[idx] = probs


def _predict_crops(predictors, crops_path: Path, crops: dict, keep: np.ndarray, batch_size: int) -> list[_TrialBuffer]:
    n = int(keep.sum())
    buffers = [_TrialBuffer(n) for _ in predictors]
    positions = np.flatnonzero(keep)
    file_rows = crops["rows"][positions]
    chunk = max(1, batch_size) * 4
    with h5py.File(crops_path, "r") as fh, progress(total=n, desc="predicting", unit="crop") as bar:
        images_ds = fh["images"]
        for start in range(0, n, chunk):
            idx = np.arange(start, min(n, start + chunk))
            images = images_ds[file_rows[idx]]  # rows are increasing: h5py fancy indexing
            classes = [str(c) for c in crops["class"][positions[idx]]]
            for predictor, buf in zip(predictors, buffers):
                buf.put(idx, _predict_batch(predictor, images, classes, batch_size))
            bar.update(len(idx))
    return buffers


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
        return M.rotations_in_both(rot, "camera")
    if all(k in group for k in ("azimuth", "elevation", "theta")):
        angles = [np.asarray(group[k][()], dtype=np.float64).ravel() for k in ("azimuth", "elevation", "theta")]
        if any(len(a) != n for a in angles):
            raise InputError(f"{where}azimuth, elevation, theta must each have {n} rows", path=path)
        return M.angles_to_both(*angles)
    raise InputError(f"{where}needs a dataset 'rotation' (N x 3 x 3, camera convention) or 'azimuth', "
                     "'elevation', 'theta' (degrees)", path=path)


def _read_prediction_file(path: Path, n_objects: int) -> tuple[np.ndarray, list[dict]]:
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


def _errors(pred: dict, truth: dict, convention: str) -> np.ndarray:
    key = "rotation" if convention == "camera" else "rotation_paper"
    return M.rotation_errors_deg(pred[key], truth[key])


# --------------------------------------------------------------------------- detections

def _crop_image_boxes(item) -> np.ndarray:
    """Cut the boxes of one image: ``(path, boxes (k, 4) 1-based, size, mode, expected (w, h) or None)``."""
    from posepipe.geometry.crops import crop_image
    from posepipe.io.images import read_image_rgb

    path, boxes, size, mode, expected = item
    image = read_image_rgb(path, expected_size=expected)
    return np.stack([crop_image(image, b, size, mode) for b in boxes])


def _detection_poses(manifest, inputs, predictors, det, match, gt, objects) -> list[dict] | None:
    """Predicted poses of every detection row per trial (NaN where not predicted), or None."""
    m = len(det)
    if predictors:
        if objects["root"] is None:
            raise InputError("annotations.h5 has no attribute 'root' (the dataset folder)", path=inputs.paths["annotations"])
        recorded_root(inputs.paths["annotations"])  # one line naming the root when it is gone
        tp = np.flatnonzero(match.true_positive)
        obj_rows = gt.object[match.gt[tp]]
        # group the true positives by source image, in first-seen order (deterministic)
        by_image: dict[str, list[int]] = {}
        for pos, row in zip(tp, obj_rows):
            by_image.setdefault(str(objects["image"][row]), []).append(int(pos))
        size = int(predictors[0].image_size)
        mode = manifest["detections"]["crop_mode"]
        items, members = [], []
        for image, positions in by_image.items():
            row = gt.object[match.gt[positions[0]]]
            expected = None
            if "width" in objects and "height" in objects and np.isfinite(objects["width"][row]):
                expected = (int(objects["width"][row]), int(objects["height"][row]))
            items.append((str(objects["root"] / image), det.bbox[positions], size, mode, expected))
            members.append(np.asarray(positions))
        buffers = [_TrialBuffer(m) for _ in predictors]
        for crops, positions in zip(inputs.runner.map(_crop_image_boxes, items, desc="cropping detections",
                                                      unit="image"), members):
            classes = [str(c) for c in det.cls[positions]]
            for predictor, buf in zip(predictors, buffers):
                buf.put(positions, _predict_batch(predictor, crops, classes, manifest["batch_size"]))
        return [dict(b.data) for b in buffers]
    if det.has_pose:
        return [M.angles_to_both(det.azimuth, det.elevation, det.theta)]
    return None


def _score_detections(manifest, det, match, gt, objects, poses, scored_rows, conventions) -> dict:
    bins = [int(k) for k in manifest["detections"]["avp_bins"]]
    gt_truth = _gt_from_annotations(objects, gt.object)
    gt_fine = objects["has_viewpoint"][gt.object]
    # scored objects (ground-truth-box evaluation) -> ground-truth index, via (image, class, box)
    key_to_gt = {(gt.image[i], gt.cls[i], tuple(gt.bbox[i].tolist())): i for i in range(len(gt.object))}
    stems = np.asarray([Path(p).stem for p in objects["image"]], dtype=object)
    scored_gt = np.asarray([key_to_gt.get((stems[r], objects["class"][r], tuple(objects["bbox"][r].tolist())), -1)
                            for r in scored_rows], dtype=np.int64)
    scored_cls = objects["class"][scored_rows]
    classes = [c for c in CLASSES if c in det.classes]
    tp = match.true_positive
    out = {}
    for convention in conventions:
        key = "rotation" if convention == "camera" else "rotation_paper"
        trials = []
        for pose in (poses or [None]):
            errors = np.full(len(det), np.nan)
            correct: dict[str, np.ndarray] = {}
            if pose is not None:
                idx = np.flatnonzero(tp)
                truth = gt_truth[key][match.gt[idx]]
                errors[idx] = M.rotation_errors_deg(pose[key][idx], truth)
                errors[idx] = np.where(gt_fine[match.gt[idx]], errors[idx], np.nan)
                correct["ARP_pi/6"] = np.nan_to_num(errors, nan=np.inf) < M.ACC_THRESHOLD_DEG
                gt_bins = {k: M.azimuth_bins(gt_truth["azimuth"], k) for k in bins}
                for k in bins:
                    pred_bins = M.azimuth_bins(pose["azimuth"], k)
                    flags = np.zeros(len(det), dtype=bool)
                    flags[idx] = (pred_bins[idx] == gt_bins[k][match.gt[idx]]) & (pred_bins[idx] >= 0)
                    correct[f"AVP_{k}"] = flags
            per_class = {}
            for cls in classes:
                sel = det.cls == cls
                entry = detmod.detection_curves(det.score[sel], tp[sel], gt.count(cls),
                                                {k: v[sel] for k, v in correct.items()})
                # scored objects of this class that a true positive took, and their errors
                objs = scored_gt[scored_cls == cls]
                taken = {int(g): float(e) for g, e in zip(match.gt[sel & tp], errors[sel & tp])}
                detected = [taken[g] for g in objs if g >= 0 and g in taken]
                entry["%Detected"] = float(len(detected) / len(objs)) if len(objs) else None
                if pose is not None and detected:
                    s = M.summarize_errors(detected)
                    entry["%Correct"], entry["MedErr"] = s[M.ACC], s[M.MEDERR]
                else:
                    entry["%Correct"], entry["MedErr"] = None, None
                entry["n_ground_truth"] = gt.count(cls)
                entry["n_detections"] = int(sel.sum())
                per_class[cls] = {k: (detmod.finite_or_none(v) if isinstance(v, float) else v) for k, v in entry.items()}
            names = ["AP"] + list(correct) + ["%Detected", "%Correct", "MedErr"]
            mean = {}
            for name in names:
                vals = [per_class[c][name] for c in classes if per_class[c][name] is not None]
                mean[name] = float(np.mean(vals)) if vals else None
            trials.append({"per_class": per_class, "mean": mean})
        names = list(trials[0]["mean"])
        agg = M.aggregate_trials(trials, metrics=names) if classes else {"per_class": {}, "mean": {}}
        for cls, entry in agg["per_class"].items():
            entry.pop("n", None)
            for count in ("n_ground_truth", "n_detections"):
                entry[count] = trials[0]["per_class"][cls][count]
        out[convention] = {"trials": trials, "per_class": agg["per_class"], "mean": agg["mean"], "metrics": names}
    return out


def _detections(manifest, inputs, objects, predictors, scored_rows, conventions, log):
    spec = manifest["detections"]
    image_ids = None
    if spec["format"] != "csv":
        listed = inputs.paths.get("image_list")
        if listed is None:
            raise InputError(f"the {spec['format']} format needs the image list (val.txt)",
                             hint="set detections.image_list or --image-list")
        image_ids = detmod.read_image_list(listed)
    det = detmod.read_detections(inputs.paths["detections"], spec["format"], image_ids)
    in_split = np.flatnonzero(objects["split"] == manifest["split"])
    stems = np.asarray([Path(p).stem for p in objects["image"][in_split]], dtype=object)
    gt = detmod.ground_truth(stems, objects["class"][in_split], objects["bbox"][in_split],
                             objects["difficult"][in_split], in_split, prefer=objects["has_viewpoint"][in_split])
    match = detmod.match_detections(det, gt, spec["iou"])
    poses = _detection_poses(manifest, inputs, predictors, det, match, gt, objects)
    if poses is None:
        log("detections carry no poses and no RUN predicts them: AP only")
    section = {"format": spec["format"], "path": str(inputs.paths["detections"]), "iou": spec["iou"],
               "detections": len(det), "true_positives": int(match.true_positive.sum()),
               "ground_truth": {c: gt.count(c) for c in CLASSES if c in det.classes},
               "per_convention": _score_detections(manifest, det, match, gt, objects, poses, scored_rows,
                                                   conventions)}
    return section, (det, match, gt, poses)


# --------------------------------------------------------------------------- writing

def _write_predictions(path: Path, name: str, split: str, rows, classes, truth, trials, det_payload) -> None:
    with h5py.File(path, "w") as fh:
        fh.attrs["name"] = name
        fh.attrs["split"] = split
        fh.attrs["trials"] = len(trials)
        fh.create_dataset("object", data=np.asarray(rows, dtype=np.int64))
        write_strings(fh, "class", [str(c) for c in classes])
        for key in ("azimuth", "elevation", "theta"):
            fh.create_dataset(f"true_{key}", data=np.asarray(truth[key], dtype=np.float64))
        for t, trial in enumerate(trials):
            g = fh.create_group(f"trial-{t}")
            for key in ("rotation", "rotation_paper", "azimuth", "elevation", "theta"):
                g.create_dataset(key, data=np.asarray(trial[key], dtype=np.float64))
            g.create_dataset("error", data=trial["error"])
            g.create_dataset("error_paper", data=trial["error_paper"])
            if trial.get("probabilities") is not None:
                g.create_dataset("probabilities", data=trial["probabilities"], compression="gzip", compression_opts=1)
        if det_payload is not None:
            det, match, gt, poses = det_payload
            d = fh.create_group("detections")
            write_strings(d, "image", [str(v) for v in det.image])
            write_strings(d, "class", [str(v) for v in det.cls])
            d.create_dataset("bbox", data=det.bbox)
            d.create_dataset("score", data=det.score)
            d.create_dataset("object", data=np.where(match.gt >= 0, gt.object[np.maximum(match.gt, 0)], -1))
            d.create_dataset("iou", data=match.iou)
            for t, pose in enumerate(poses or []):
                g = fh.require_group(f"trial-{t}").create_group("detections")
                for key in ("rotation", "azimuth", "elevation", "theta"):
                    g.create_dataset(key, data=np.asarray(pose[key], dtype=np.float64))


def _fmt(stat: dict | None, digits: int) -> str:
    return fmt_stat(stat, digits, separator="+-")  # plain ASCII in the terminal summary


def _summary(result: dict) -> str:
    lines = []
    for convention, block in result["metrics"].items():
        classes = list(block["per_class"])
        lines.append(f"{result['name']} ({result['split']}, {convention} convention, {result['trials']} trial(s), "
                     f"{result['objects']} objects)")
        header = ["metric"] + classes + ["mean"]
        rows = [[M.MEDERR] + [_fmt(block["per_class"][c][M.MEDERR], 1) for c in classes] + [_fmt(block["mean"][M.MEDERR], 2)],
                [M.ACC] + [_fmt(block["per_class"][c][M.ACC], 2) for c in classes] + [_fmt(block["mean"][M.ACC], 3)]]
        lines += text_table(header, rows)
    det = result.get("detection")
    if det:
        for convention, block in det["per_convention"].items():
            classes = list(block["per_class"])
            lines.append(f"detections ({det['format']}, {det['detections']} boxes, {convention} convention)")
            header = ["metric"] + classes + ["mean"]
            rows = [[name] + [_fmt(block["per_class"][c][name], 3) for c in classes] + [_fmt(block["mean"][name], 3)]
                    for name in block["metrics"]]
            lines += text_table(header, rows)
    return "\n".join(lines)


# --------------------------------------------------------------------------- run

def run(manifest: dict, inputs) -> dict:
    name = evaluation_name(manifest)
    split = manifest["split"]
    conventions = _conventions(manifest)
    objects = _read_objects(inputs.paths["annotations"])
    predictors = []
    info = None
    skipped_classes: list[str] = []
    trials: list[dict] = []
    rows = np.zeros(0, dtype=np.int64)
    classes = np.zeros(0, dtype=object)
    truth = {k: np.zeros(0) for k in ("azimuth", "elevation", "theta")}
    source = "detections"

    if manifest["run"]:
        source = "run"
        run_dir = inputs.paths["run"].parent
        info = run_info(run_dir)
        dirs = trial_dirs(run_dir)
        if not dirs:
            raise InputError("run has no trial-<i>/ folders", path=run_dir, hint="train it with `posepipe train`")
        predictors = [_load_predictor(d, manifest["device"]) for d in dirs]
        crops = _read_crops(inputs.paths["crops"], split)
        if not len(crops["rows"]):
            raise InputError(f"no crops of split {split!r}", path=inputs.paths["crops"],
                             hint="check --split and the crop protocol")
        known = set(predictors[0].classes)
        for p in predictors[1:]:
            known &= set(p.classes)
        keep = np.asarray([c in known for c in crops["class"]], dtype=bool)
        skipped_classes = sorted(set(crops["class"][~keep].tolist()))
        if skipped_classes:
            inputs.log(f"the run does not predict {', '.join(skipped_classes)}: left out")
        if not keep.any():
            raise InputError("the run predicts none of the classes of the crops", path=run_dir)
        buffers = _predict_crops(predictors, inputs.paths["crops"], crops, keep, manifest["batch_size"])
        rows, classes = crops["object"][keep], crops["class"][keep]
        gt = {k: crops[k][keep] for k in ("rotation", "rotation_paper", "azimuth", "elevation", "theta")}
        for buf in buffers:
            trial = dict(buf.data)
            trial["probabilities"] = buf.probabilities
            trials.append(trial)
        truth = gt
    elif manifest["predictions"]:
        source = "predictions"
        obj, file_trials = _read_prediction_file(inputs.paths["predictions"], objects["count"])
        in_split = objects["split"][obj] == split
        if not in_split.any():
            raise InputError(f"none of the predicted objects is in split {split!r}", path=inputs.paths["predictions"],
                             hint="check --split")
        if (~in_split).any():
            inputs.log(f"{int((~in_split).sum())} predicted objects are not in split {split!r}: left out")
        rows = obj[in_split]
        classes = objects["class"][rows]
        truth = _gt_from_annotations(objects, rows)
        missing = ~objects["has_viewpoint"][rows]
        if missing.any():
            raise InputError(f"object {int(rows[missing][0])} has no fine viewpoint to compare with",
                             path=inputs.paths["predictions"])
        trials = [{k: v[in_split] for k, v in t.items()} for t in file_trials]

    if trials:
        for trial in trials:
            trial["error"] = _errors(trial, truth, "camera")
            trial["error_paper"] = _errors(trial, truth, "paper")
        metrics = {c: _score([t["error" if c == "camera" else "error_paper"] for t in trials], classes)
                   for c in conventions}
        scored_rows = rows
    else:
        metrics = {}
        scored_rows = np.flatnonzero((objects["split"] == split) & objects["has_viewpoint"] & ~objects["truncated"]
                                     & ~objects["occluded"] & ~objects["difficult"])

    detection, det_payload = None, None
    if manifest["detections"]["path"]:
        detection, det_payload = _detections(manifest, inputs, objects, predictors, scored_rows, conventions,
                                             inputs.log)
    elif not trials:
        raise InputError("nothing to evaluate", hint="give a RUN, --predictions FILE.h5 or --detections PATH")

    out_dir = Path(inputs.output)
    out_dir.mkdir(parents=True, exist_ok=True)
    n_trials = len(trials) or len(det_payload[3] or [None])
    result = {"name": name, "run": manifest["run"] or None, "split": split, "source": source,
              "trials": n_trials, "conventions": conventions, "objects": int(len(rows)),
              "skipped_classes": skipped_classes, "run_info": info, "metrics": metrics, "detection": detection}
    _write_predictions(out_dir / "predictions.h5", name, split, rows, classes, truth, trials, det_payload)
    (out_dir / "metrics.json").write_text(json.dumps(_json_safe(result), indent=1, sort_keys=True) + "\n")
    return {"summary": _summary(result)}


def _json_safe(node):
    if isinstance(node, dict):
        return {str(k): _json_safe(v) for k, v in node.items()}
    if isinstance(node, (list, tuple)):
        return [_json_safe(v) for v in node]
    if isinstance(node, (np.floating, float)):
        return None if not math.isfinite(float(node)) else float(node)
    if isinstance(node, np.integer):
        return int(node)
    if isinstance(node, np.bool_):
        return bool(node)
    return node


STAGE = Stage(
    name="evaluate",
    version=1,
    summary="Predict and score a run: MedErr, Acc_pi/6 per class over trials; detection AP, ARP, AVP.",
    run=run,
    output=_output,
    inputs=_inputs,
    output_kind="dir",
    upstream=("prepare-pascal3d", "crop", "train"),
    options=(
        Argument("run", "run", "Run name under runs/ (every trial is evaluated).", required=False),
        Option(("--split",), "split", "Split to score (default test).", metavar="SPLIT"),
        Option(("--convention",), "convention", "Rotation convention of the metrics.", choices=CONVENTION_CHOICES),
        Option(("--predictions",), "predictions", "Score predictions made elsewhere (HDF5: object + rotation "
               "or azimuth/elevation/theta).", metavar="FILE.h5", parse=_abs_path),
        Option(("--name",), "name", "Evaluation name when there is no RUN (default: the file's stem).",
               metavar="NAME"),
        Option(("--detections",), "detections.path", "Detected boxes to score with the Pascal3D+ toolkit's "
               "AP / ARP / AVP.", metavar="PATH", parse=_abs_path),
        Option(("--detections-format",), "detections.format", "Format of --detections.", choices=detmod.FORMATS),
        Option(("--image-list",), "detections.image_list", "Image list of the MAT detection formats (val.txt).",
               metavar="FILE", parse=_abs_path),
        Option(("--device",), "device", "Torch device of the predictor (cpu, cuda).", metavar="DEVICE"),
        Option(("--batch-size",), "batch_size", "Prediction batch size.", metavar="N"),
    ),
    checks={
        "convention": Check(choices=CONVENTION_CHOICES),
        "detections.format": Check(choices=detmod.FORMATS),
        "detections.iou": Check(min=0.0, max=1.0),
        "detections.avp_bins": Check(min=1),
        "detections.crop_mode": Check(choices=CROP_MODES),
        "batch_size": Check(min=1),
    },
    examples="""
posepipe evaluate mg+-axis-angle            # the run folder runs/mg+-axis-angle of `posepipe train mg+`
posepipe evaluate mg+-axis-angle --convention both
posepipe evaluate --predictions other_method.h5 --name other
posepipe evaluate mg+-axis-angle --detections ../shared/pascal3d/detections --detections-format r4cnn
posepipe evaluate --detections dets_with_poses.csv --detections-format csv
""",
    instances=_instances,
)
