"""`posepipe demo --dataset objectnet3d --quick`: the whole chain on the built-in synthetic ObjectNet3D.

synth objectnet3d -> prepare objectnet3d -> synth / prepare renderforcnn -> crop -> jitter ->
dictionary -> train -> evaluate (with the synthetic detections: the toolbox's metrics) -> report,
with a smaller override through `--manifest` (the demo's documented way to change its values).
Two of the five classes (can, cup) are not Pascal3D+'s: every file and table of the chain must
carry them, so the test fails wherever Pascal3D+'s 12-class constant decides a class list again.
"""

import json

import h5py
import pytest

from posepipe.io.h5 import read_strings

from helpers.small_chain import cli

TINY = """[quick]
images = 30
rendered_per_class = 6
size = 32
k = 4
models = ["mg+"]
steps_per_epoch = 2
warmup_steps = 0
monitor_every = 0
"""
OWN = {"can", "cup"}  # ObjectNet3D's own classes (stand-in models)
CLASSES = ["bottle", "can", "car", "chair", "cup"]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("objectnet3d-demo")
    override = tmp / "tiny.toml"
    override.write_text(TINY)
    workdir = tmp / "work"
    result = cli(workdir, "demo", "--dataset", "objectnet3d", "--quick", "--manifest", str(override))
    assert result.exit_code == 0, result.output
    return workdir, result.output


def test_the_chain_starts_with_the_objectnet3d_stages_and_ends_in_a_report(demo):
    workdir, output = demo
    steps = [line.split("]")[1].split(":")[0].strip() for line in output.splitlines()
             if line.startswith("[") and ": done in" in line]
    assert steps[:2] == ["synth-objectnet3d", "prepare-objectnet3d"], output
    assert "synth-pascal3d" not in output and "prepare-pascal3d" not in output
    assert steps[-1] == "report" and (workdir / "report" / "index.html").is_file()
    with h5py.File(workdir / "annotations.h5", "r") as fh:
        assert fh.attrs["dataset"] == "objectnet3d"


def test_every_file_carries_the_data_sets_classes(demo):
    workdir, _ = demo
    for name in ("crops.h5", "jitter.h5"):
        with h5py.File(workdir / name, "r") as fh:
            assert fh.attrs["dataset"] == "objectnet3d", name
            assert json.loads(fh.attrs["dataset_classes"]) == CLASSES, name
            assert OWN <= set(read_strings(fh["class"])), name
    with h5py.File(workdir / "rendered.h5", "r") as fh:  # rendered with the stand-ins' models
        assert set(read_strings(fh["class"])) == set(CLASSES)
    assert (workdir / "data" / "renderforcnn" / "syn_images_cropped_bkg_overlaid" / "02946921").is_dir()  # can


def test_training_evaluation_and_report_cover_every_class(demo):
    workdir, _ = demo
    run = json.loads((workdir / "runs" / "mg+-axis-angle" / "run.json").read_text())
    trained = run["classes"]  # per-category heads for the data set's classes with samples in every source
    assert OWN <= set(trained) and trained == [c for c in CLASSES if c in trained]
    metrics = json.loads((workdir / "evaluations" / "mg+-axis-angle" / "test" / "metrics.json").read_text())
    assert metrics["dataset"] == "objectnet3d" and metrics["dataset_classes"] == CLASSES
    assert metrics["test_set"]["name"] == "objectnet3d-val" and metrics["test_set"]["objects"] > 0
    scored = list(metrics["metrics"]["camera"]["per_class"])
    assert OWN <= set(scored) and scored == [c for c in trained if c in scored]
    report = (workdir / "report" / "report.md").read_text()
    assert "| model | trials | " + " | ".join(scored) + " | mean |" in report
    assert "Data set: objectnet3d" in report
    assert "aero" not in report  # no column of Pascal3D+'s 12
    assert "test set objectnet3d-val: " in report


def test_the_synthetic_detections_are_scored_with_the_toolbox_metrics(demo):
    workdir, output = demo
    metrics = json.loads((workdir / "evaluations" / "mg+-axis-angle" / "test" / "metrics.json").read_text())
    det = metrics["detection"]
    assert det["format"] == "objectnet3d" and det["poses"] == "run" and det["detections"] > 0
    block = det["per_convention"]["camera"]
    assert block["metrics"] == ["AP", "AP_view", "AVP", "AVS"]
    assert OWN <= set(block["per_class"]) and 0.0 < block["mean"]["AP"]["mean"] <= 1.0
    report = (workdir / "report" / "report.md").read_text()
    assert "VOCevaldetview_validation.m" in report and "| AVS |" in report
