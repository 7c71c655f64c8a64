"""``posepipe evaluate [RUN]``: predict and score a run, predictions made elsewhere, or detections.

Reference (inputs, outputs and every stored field): ``docs/evaluate.md``, section
"Reference: `posepipe evaluate`".

Convention: camera and paper (posepipe.geometry), degrees; a predictor's output is in its
    run's convention and converted through the angles (:func:`posepipe.geometry.so3.rotations_in_both`).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from posepipe.core.errors import InputError
from posepipe.core.stage import Argument, Check, Option, Stage
from posepipe.core.tables import fmt_stat, text_table
from posepipe.evaluation import metrics as M
from posepipe.evaluation import sources as S
from posepipe.evaluation import test_sets as T
from posepipe.evaluation.config import EvaluateConfig
from posepipe.io import contracts as C
from posepipe.io.h5 import recorded_root
from posepipe.io.runs import trial_dirs
from posepipe.names import ANGLE_KEYS, CONVENTION_CHOICES
from posepipe.names import PLAIN_CROP_MODES as CROP_MODES
from posepipe.objectnet3d import detections as toolbox_detections
from posepipe.objectnet3d.layout import DATASET as OBJECTNET3D
from posepipe.pascal3d import detections as detmod
from posepipe.pascal3d.crops import CropSettings
from posepipe.pascal3d.layout import VOC_MAIN, dataset_name

# --detections-format: the Pascal3D+ formats and the ObjectNet3D toolbox's result files
DETECTION_FORMATS = detmod.FORMATS + (toolbox_detections.FORMAT,)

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
    folder = T.folder_name(manifest["split"], manifest["test_set"], manifest["error"])
    try:
        name = evaluation_name(manifest)
    except InputError:
        # the default manifest names nothing; _inputs says so (the executor also asks upstream
        # stages for their default output paths, which must not fail)
        return f"{C.EVALUATIONS}/-/{folder}"
    if "/" in name or name in ("", ".", ".."):
        raise InputError(f"bad evaluation name {name!r}", hint="a run name under runs/, without slashes")
    return f"{C.EVALUATIONS}/{name}/{folder}"


def _dataset_root(annotations: Path) -> Path | None:
    try:
        with C.open_input(annotations, "annotations") as fh:
            return recorded_root(annotations, fh, must_exist=False)
    except InputError:
        return None


def _dataset_of(annotations: Path) -> str | None:
    """The data set ``annotations.h5`` records (``pascal3d`` where it names none), None with no
    readable file."""
    if not annotations.is_file():
        return None
    try:
        with C.open_input(annotations, "annotations") as fh:
            return dataset_name(fh.attrs)
    except InputError:
        return None


def for_dataset(config: EvaluateConfig, dataset: str | None) -> EvaluateConfig:
    """The settings as they apply to the data set of the work directory: on ObjectNet3D the
    Pascal3D+ defaults (test set voc12val-easy, detections in r4cnn files) mean the data set's own
    (test set objectnet3d-val, the toolbox's result files); the toolbox's format on Pascal3D+ is
    an :class:`InputError`."""
    det = config.detections
    if dataset == OBJECTNET3D:
        test_set = T.OBJECTNET3D_DEFAULT if config.test_set == T.DEFAULT else config.test_set
        fmt = toolbox_detections.FORMAT if det.format == "r4cnn" else det.format
        return replace(config, test_set=test_set, detections=replace(det, format=fmt))
    _check_format(det.path, det.format, dataset)
    return config


def _check_format(path: str, fmt: str, dataset: str | None) -> None:
    if path and fmt == toolbox_detections.FORMAT and dataset != OBJECTNET3D:
        raise InputError("the objectnet3d detections format is the ObjectNet3D toolbox's; annotations.h5 holds "
                         "Pascal3D+", hint=f"--detections-format one of {', '.join(detmod.FORMATS)}")


def _image_list_path(manifest, annotations: Path) -> Path | None:
    if manifest["detections"]["image_list"]:
        return Path(manifest["detections"]["image_list"])
    if _dataset_of(annotations) == OBJECTNET3D:
        return None  # the toolbox's files name their images
    root = _dataset_root(annotations) if annotations.exists() else None
    return None if root is None else root / VOC_MAIN / "val.txt"


def _inputs(manifest, workdir: Path) -> dict[str, Path]:
    workdir = Path(workdir)
    paths = {"annotations": workdir / C.ANNOTATIONS}
    if manifest["run"] and manifest["predictions"]:
        raise InputError("give either a RUN or --predictions, not both")
    if manifest["run"]:
        run_dir = workdir / C.RUNS / manifest["run"]
        if not run_dir.is_dir():
            runs = sorted(p.name for p in (workdir / C.RUNS).glob("*") if (p / C.RUN_JSON).exists())
            close = [r for r in runs if r.startswith(manifest["run"] + "-")]
            none_yet = f"train one with `{C.producer_command('runs')} MODEL`"
            raise InputError(f"no run {manifest['run']!r} under runs/", path=workdir / C.RUNS,
                             hint=f"did you mean {close[0]!r}?" if len(close) == 1 else
                             (f"runs here: {', '.join(runs)}" if runs else none_yet))
        paths["crops"] = workdir / C.CROPS
        paths["run"] = run_dir / C.RUN_JSON
        for trial in trial_dirs(run_dir):
            paths[f"model-{trial.name}"] = trial / C.MODEL_FILE
    elif manifest["predictions"]:
        paths["predictions"] = Path(manifest["predictions"])
    det = manifest["detections"]
    if det["path"]:
        paths["detections"] = Path(det["path"])
        if paths["annotations"].is_file():
            _check_format(det["path"], det["format"], _dataset_of(paths["annotations"]))
        listed = _image_list_path(manifest, paths["annotations"])
        # the MAT formats need it; a CSV uses it (when there) to rank equal scores as the toolkit
        if listed is not None and (det["format"] != "csv" or det["image_list"] or listed.is_file()):
            paths["image_list"] = listed
        if not manifest["run"] and not manifest["predictions"] and (workdir / C.CROPS).exists():
            paths["crops"] = workdir / C.CROPS
    evaluation_name(manifest)  # nothing to evaluate: say so now
    return paths


def _instances(workdir: Path) -> list[dict]:
    """CLI values of every evaluation in the work directory (for ``posepipe status``)."""
    from posepipe.core.cache import STAMP_FILE
    from posepipe.core.manifest import default_manifest

    defaults, _ = default_manifest(STAGE)
    flat_defaults = _flatten(defaults)
    found = []
    for stamp in sorted(Path(workdir).glob(f"{C.EVALUATIONS}/*/*/{STAMP_FILE}")):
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


def _fmt(stat: dict | None, digits: int) -> str:
    return fmt_stat(stat, digits, separator="+-")  # plain ASCII in the terminal summary


CONVENTION_NOTE = {"camera": "camera (truth)", "paper": "paper (vs paper)"}


ERROR_NOTE = {M.SPECTRAL_NORM: "spectral-norm evaluator (Render-for-CNN's ||logm||_2 / sqrt(2)): angles sqrt(2) "
                             "too small, not the geodesic"}


def _set_line(result: dict) -> str:
    """``test set voc12val-easy: 5 objects`` and the evaluator when it is not the geodesic."""
    note = ERROR_NOTE.get(result.get("error", M.GEODESIC))
    return T.count_line(result.get("test_set")) + (f"; {note}" if note else "")


def _summary(result: dict) -> str:
    """One table per source with the conventions side by side (a row per metric and convention),
    each headed by its test set and object count."""
    lines = []
    blocks = result["metrics"]
    if blocks:
        first = next(iter(blocks.values()))
        classes = list(first["per_class"])
        lines.append(f"{result['name']} ({result['split']}, {_set_line(result)}; {' and '.join(blocks)} convention"
                     f"{'s side by side' if len(blocks) > 1 else ''}, {result['trials']} trial(s))")
        header = ["metric", "convention"] + classes + ["mean"]
        rows = []
        for metric, digits, mean_digits in ((M.MEDERR, 1, 2), (M.ACC, 2, 3)):
            for convention, block in blocks.items():
                rows.append([metric, CONVENTION_NOTE.get(convention, convention)]
                            + [_fmt(block["per_class"][c][metric], digits) for c in classes]
                            + [_fmt(block["mean"][metric], mean_digits)])
        lines += text_table(header, rows)
    symmetric = result.get("symmetric")
    if symmetric:
        lines += _symmetric_summary(symmetric)
    det = result.get("detection")
    if det:
        per = det["per_convention"]
        first = next(iter(per.values()))
        classes = list(first["per_class"])
        if det["format"] == toolbox_detections.FORMAT:
            lines.append(f"detections (objectnet3d toolbox: AP, AP_view, AVP and AVS as VOCevaldetview_validation.m; "
                         f"{det['detections']} boxes, poses of the {det['poses']}, camera convention; "
                         f"{_set_line(result)})")
        else:
            lines.append(f"detections ({det['format']}, {det['detections']} boxes, {' and '.join(per)} convention"
                         f"{'s side by side' if len(per) > 1 else ''}; %Detected of {_set_line(result)})")
        header = ["metric", "convention"] + classes + ["mean"]
        rows = []
        for name in first["metrics"]:
            for convention, block in per.items():
                if name in block["metrics"]:
                    rows.append([name, CONVENTION_NOTE.get(convention, convention)]
                                + [_fmt(block["per_class"][c][name], 3) for c in classes]
                                + [_fmt(block["mean"][name], 3)])
        lines += text_table(header, rows)
    return "\n".join(lines)


def _symmetric_summary(symmetric: dict) -> list[str]:
    """The symmetric classes by the symmetry-aware error, a row per metric and convention; the
    mean column is over every class, the symmetric ones scored so."""
    classes = list(symmetric["classes"])
    kinds = ", ".join(f"{c} {s['symmetry']}" + (f" {s['order']}-fold" if s["order"] and s["order"] > 1 else "")
                      for c, s in symmetric["classes"].items())
    lines = [f"symmetry-aware error ({kinds}; {symmetric['table']}): the least error over the class's turns "
             "about its up axis; mean over every class, these scored so"]
    rows = []
    for metric, digits, mean_digits in ((M.MEDERR, 1, 2), (M.ACC, 2, 3)):
        for convention, block in symmetric["metrics"].items():
            rows.append([metric, CONVENTION_NOTE.get(convention, convention)]
                        + [_fmt(block["per_class"][c][metric], digits) for c in classes]
                        + [_fmt(block["mean"][metric], mean_digits)])
    return lines + text_table(["metric", "convention"] + classes + ["mean"], rows)


# --------------------------------------------------------------------------- run

# the objects of a test set that crops.h5 lacks, cut into the output folder while they are predicted
CUT_CROPS = ".test-set-crops.h5"


def _crops_recipe(crops: Path) -> tuple[CropSettings, bool, float]:
    """How ``crops.h5`` was cut: its size and mode, and the borders, box clipping and focal
    length of the crop manifest its stamp records (the crop stage's defaults where it has none),
    uncompressed (the cut crops live only while they are predicted)."""
    from posepipe.core.cache import StampError, read_stamp
    from posepipe.core.manifest import default_manifest
    from posepipe.core.registry import load

    try:
        stamp = read_stamp(crops, "file")
    except StampError:
        stamp = None
    recorded = stamp["manifest"] if stamp else default_manifest(load("crop"))[0]
    with C.open_input(crops, "crops", require=("images",)) as fh:
        size = int(fh.attrs["size"]) if "size" in fh.attrs else int(fh["images"].shape[1])
        mode = str(fh.attrs.get("mode", recorded["mode"]))
    settings = CropSettings(size=size, mode=mode, border=recorded["border"], fill=int(recorded["fill"]), codec="none")
    return settings, bool(recorded["clip_boxes"]), float(recorded["focal_pixels"])


def _scored_rows(config: EvaluateConfig, objects: dict, pose) -> np.ndarray:
    """The objects a detections evaluation counts in ``%Detected`` (and metrics.json's test set
    record): the pose evaluation's, else the test set's (all-crops: the split's fine,
    untruncated, unoccluded, not difficult ones, :func:`posepipe.evaluation.sources.default_scored_rows`)."""
    if pose is not None:
        return pose.rows
    spec = T.named(config.test_set)
    return T.select(spec, objects, config.split) if spec.is_filter else S.default_scored_rows(objects, config.split)


def run(manifest: dict, inputs) -> dict:
    """Dispatch to the source's evaluator (:mod:`posepipe.evaluation.sources`) and write the outputs."""
    name = evaluation_name(manifest)
    paths = inputs.paths
    objects = S.read_objects(paths["annotations"])
    config = for_dataset(EvaluateConfig.from_manifest(manifest), objects["dataset"].get("dataset"))
    out_dir = Path(inputs.output)
    out_dir.mkdir(parents=True, exist_ok=True)
    cut_path = out_dir / CUT_CROPS

    def cut(rows: np.ndarray) -> Path:
        settings, clip_boxes, focal_pixels = _crops_recipe(paths["crops"])
        return S.cut_crops(paths["annotations"], rows, cut_path, objects["root"], settings, clip_boxes, focal_pixels,
                           inputs.runner)

    pose = None
    try:
        if config.run:
            pose = S.evaluate_run(config, paths, objects, _load_predictor, inputs.log, cut=cut)
        elif config.predictions:
            pose = S.evaluate_predictions(config, paths, objects, inputs.log)
    finally:
        cut_path.unlink(missing_ok=True)
    detection = None
    scored_rows = _scored_rows(config, objects, pose)
    if config.detections.path and config.detections.format == toolbox_detections.FORMAT:
        detection = S.evaluate_toolbox_detections(config, paths, objects, inputs.runner, inputs.log,
                                                  predictors=pose.predictors if pose else ())
    elif config.detections.path:
        detection = S.evaluate_detections(config, paths, objects, inputs.runner, inputs.log,
                                          predictors=pose.predictors if pose else (), scored_rows=scored_rows)
    scored_classes = objects["class"][scored_rows]
    result = S.metrics_record(name, config, pose, detection, scored_classes) | objects["dataset"]
    if pose is None:
        rows, classes = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=object)
        truth, trials = {k: np.zeros(0) for k in ANGLE_KEYS}, []
    else:
        rows, classes, truth, trials = pose.rows, pose.classes, pose.truth, pose.trials
    S.write_predictions(out_dir / C.PREDICTIONS, name, config.split, rows, classes, truth, trials, detection,
                        config.test_set, config.error)
    (out_dir / C.METRICS).write_text(json.dumps(S.json_safe(result), indent=1, sort_keys=True) + "\n")
    return {"summary": _summary(result)}


STAGE = Stage(
    name="evaluate",
    version=4,  # 4: run_info names the network width (network.width) among its factors
    run=run,
    output=_output,
    inputs=_inputs,
    output_kind="dir",
    upstream=("prepare-pascal3d", "crop", "train"),
    options=(
        Argument("run", "run", "Run name under runs/ (every trial is evaluated).", required=False),
        Option(("--split",), "split", "Split to score (default test).", metavar="SPLIT"),
        Option(("--test-set",), "test_set", "Which objects of the split are scored (default voc12val-easy, the "
               "paper's; docs/evaluate.md, \"Test sets\").", choices=T.NAMES),
        Option(("--error",), "error", "Error measure: geodesic (default) or spectral-norm (Render-for-CNN's "
               "evaluator, sqrt(2) too small; only to compare with its numbers).", choices=M.ERRORS),
        Option(("--convention",), "convention", "Rotation convention of the metrics.", choices=CONVENTION_CHOICES),
        Option(("--predictions",), "predictions", "Score predictions made elsewhere (HDF5: object + rotation "
               "or azimuth/elevation/theta).", metavar="FILE.h5", parse=_abs_path),
        Option(("--name",), "name", "Evaluation name when there is no RUN (default: the file's stem).",
               metavar="NAME"),
        Option(("--detections",), "detections.path", "Detected boxes to score: the Pascal3D+ toolkit's "
               "AP / ARP / AVP, or on ObjectNet3D the toolbox's AP / AVP / AVS (a folder of "
               "detections_<class>.txt).", metavar="PATH", parse=_abs_path),
        Option(("--detections-format",), "detections.format", "Format of --detections.", choices=DETECTION_FORMATS),
        Option(("--image-list",), "detections.image_list", "Image list of the MAT detection formats (val.txt).",
               metavar="FILE", parse=_abs_path),
        Option(("--device",), "device", "Torch device of the predictor (auto, cpu, cuda, cuda:N).",
               metavar="DEVICE"),
        Option(("--batch-size",), "batch_size", "Prediction batch size.", metavar="N"),
    ),
    checks={
        "convention": Check(choices=CONVENTION_CHOICES),
        "test_set": Check(choices=T.NAMES),
        "error": Check(choices=M.ERRORS),
        "detections.format": Check(choices=DETECTION_FORMATS),
        "detections.iou": Check(min=0.0, max=1.0),
        "detections.avp_bins": Check(min=1),
        "detections.crop_mode": Check(choices=CROP_MODES),
        "batch_size": Check(min=1),
    },
    examples="""
posepipe evaluate mg+-axis-angle            # the run folder runs/mg+-axis-angle of `posepipe train mg+`
posepipe evaluate mg+-axis-angle --convention camera   # the truth only
posepipe evaluate mg+-axis-angle --test-set posecontrast   # -> evaluations/mg+-axis-angle/test-posecontrast/
posepipe evaluate mg+-axis-angle --error spectral-norm     # Render-for-CNN's evaluator, to compare old numbers
posepipe evaluate --predictions other_method.h5 --name other
posepipe evaluate mg+-axis-angle --detections ../shared/pascal3d/detections --detections-format r4cnn
posepipe evaluate --detections dets_with_poses.csv --detections-format csv
""",
    instances=_instances,
)
